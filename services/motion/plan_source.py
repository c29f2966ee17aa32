"""Where the job runner gets its grasp plans: a small async interface, implemented elsewhere.

Motion knows plans only as `shared.plan.GraspPlan` messages; it never imports perception or
grasp. Implementations: `services.site.local_plan_source` (in-process perception + planner on the
simulated camera), and over Zenoh the perception/grasp services (another module).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

from shared.plan import GraspPlan
from shared.scene import CameraPose

if TYPE_CHECKING:
    from services.motion.service import MotionService

__all__ = ["PlanSource"]


class PlanSource(ABC):
    """Capture at the current camera pose and plan one grasp on the plant in view.

    `plan` must answer within the motion service's lease period (`lease_period_s`): the job
    runner renews its heartbeat lease only when the plan source answers, so one that goes quiet
    lets the lease expire, which holds the gantry and fails the job. Answer ``no_target`` (a
    correct answer) when nothing can be grasped and ``error`` with a message when planning
    failed; raise only for a lost dependency. Implementations must not block the event loop.
    """

    name: str = "plan-source"

    @abstractmethod
    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        """A plan whose ``grasp.point_m`` is in the camera frame of `camera_pose` (gantry frame)."""

    async def attach(self, service: MotionService) -> None:
        """Called once the motion service has started, for sources that also join it (outcome
        delivery, state publishing, e-stop subscriptions); the default does nothing."""
        return None

    async def aclose(self) -> None:
        """Release what the source holds (sessions, clients); the default holds nothing."""
        return None
