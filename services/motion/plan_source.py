"""Where the job runner gets its grasp plans: a small async interface, implemented elsewhere.

Motion knows plans only as `shared.plan.GraspPlan` messages; it never imports perception or
grasp. Implementations: over Zenoh the perception and grasp services
(`services.motion.zenoh_plan_source`, motion's default), and in-process perception + planner on
the simulated camera (`services.site.local_plan_source`, composed outside motion and handed in as an
object by tests and tools).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from shared.plan import GraspPlan
from shared.scene import CameraPose

__all__ = ["PlanSource"]


class PlanSource(ABC):
    """Capture at the current camera pose and plan one grasp on the plant in view.

    `plan` must answer within its own `budget_s()` (or the motion service's lease period,
    `lease_period_s`, when that is longer or the source states no budget): the job runner holds
    its heartbeat lease that long while it waits and renews it only when the source answers, so
    one that goes quiet lets the lease expire, which holds the gantry and fails the job. Answer
    ``no_target`` (a correct answer) when nothing can be grasped and ``error`` with a message
    when planning failed; raise a `LeafGraspError` for a failed step (a camera or query timeout,
    a dependency away): the runner retries both within the cycle's budget, then records the
    plant as a ``fault`` and goes on. Implementations must not block the event loop.
    """

    name: str = "plan-source"

    @abstractmethod
    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        """A plan whose ``grasp.point_m`` is in the camera frame of `camera_pose` (gantry frame)."""

    def budget_s(self) -> float | None:
        """How long one `plan` call may take now, measured on this machine with headroom (seconds);
        None: no measured budget (the lease period bounds it)."""
        return None

    async def aclose(self) -> None:
        """Release what the source holds (clients, models); the default holds nothing."""
        return None
