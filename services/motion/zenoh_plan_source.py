"""Plans from the perception and grasp services over Zenoh: motion's default `PlanSource`.

Per cycle: ask ``…/perception/capture`` (the camera grabs, perception publishes the scene on
``…/perception/scene`` for grasp and replies with its header only), then ask
``…/grasp/plan_request`` for the plan of the scene that header names. The source owns no
session: it uses the motion node's (`zenoh_node.py`), waiting for it while the router is away.
"""

from __future__ import annotations

import asyncio
import logging
import time

import zenoh

from services.motion.config import MotionSettings
from services.motion.plan_source import PlanSource
from shared.errors import DependencyUnavailable
from shared.messages import CaptureRequest, PlanRequest
from shared.plan import GraspPlan
from shared.scene import CameraPose, SceneInfo
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import get_one

__all__ = ["ZenohPlanSource"]

log = logging.getLogger(__name__)

_RETRY_S = 0.5


class ZenohPlanSource(PlanSource):
    """Capture → scene header → plan request naming that scene, on `node`'s session."""

    name = "zenoh"

    def __init__(self, node: ZenohNode, settings: MotionSettings) -> None:
        self.node = node
        self.capture_timeout_s = settings.capture_timeout_s
        self.plan_timeout_s = settings.plan_timeout_s
        # A router restart takes ~1–2 s; capture and plan request are both safe to repeat, so ride
        # it out within most of the lease instead of failing the job (the lease still bounds it).
        self.retry_window_s = 0.75 * settings.lease_period_s

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        request = CaptureRequest(cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose)
        deadline = time.monotonic() + self.retry_window_s
        attempt = 0
        while True:
            attempt += 1
            try:
                session = await self._session(deadline)
                captured = await get_one(session, self.node.key(Topic.PERCEPTION_CAPTURE), encode(request),
                                         timeout_s=self.capture_timeout_s)
                header, _ = decode(captured.payload, SceneInfo)
                ask = PlanRequest(scene_id=header.scene_id, cycle_id=cycle_id, plant_id=plant_id)
                reply = await get_one(session, self.node.key(Topic.GRASP_PLAN_REQUEST), encode(ask),
                                      timeout_s=self.plan_timeout_s)
                plan, _ = decode(reply.payload, GraspPlan)
                return plan
            except DependencyUnavailable as exc:
                if time.monotonic() + _RETRY_S >= deadline:
                    raise
                log.warning("cycle %s: planning attempt %d failed (%s); retrying", cycle_id, attempt, exc)
                await asyncio.sleep(_RETRY_S)

    async def _session(self, deadline: float) -> zenoh.Session:
        try:
            return await self.node.connected(timeout_s=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise DependencyUnavailable(
                f"motion is not connected to the zenoh router at {self.node.endpoint}"
            ) from None
