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
from shared.budget import LearnedBudget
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

_RETRY_S, _RETRY_MAX_S = 0.5, 4.0
_RECONNECT_SLACK_S = 2.0  # a router restart takes ~1–2 s (PLATFORM.md): ridden out within one attempt


class ZenohPlanSource(PlanSource):
    """Capture → scene header → plan request naming that scene, on `node`'s session.

    Each query waits for its own learned budget (`shared.budget`: headroom × p95 of its recent
    durations, floored at ``capture_timeout_s`` / ``plan_timeout_s``); `budget_s` is their sum plus
    the time to ride out a router restart, and is what the runner holds its lease for."""

    name = "zenoh"

    def __init__(self, node: ZenohNode, settings: MotionSettings) -> None:
        self.node = node
        headroom = settings.budget_headroom
        self.capture_budget = LearnedBudget(
            "capture query", floor_s=settings.capture_timeout_s, initial_s=settings.capture_timeout_s,
            headroom=headroom, ceiling_s=max(settings.capture_timeout_s, settings.capture_timeout_max_s),
        )
        self.plan_budget = LearnedBudget(
            "plan query", floor_s=settings.plan_timeout_s, initial_s=settings.plan_timeout_s,
            headroom=headroom, ceiling_s=max(settings.plan_timeout_s, settings.plan_timeout_max_s),
        )

    def budget_s(self) -> float:
        return self.capture_budget.timeout_s + self.plan_budget.timeout_s + _RECONNECT_SLACK_S

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        request = CaptureRequest(cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose)
        # Capture and plan request are both safe to repeat: a router restart is ridden out here,
        # within this attempt's share of the budget; the runner retries anything else.
        capture_s, plan_s = self.capture_budget.timeout_s, self.plan_budget.timeout_s
        deadline = time.monotonic() + capture_s + plan_s + _RECONNECT_SLACK_S
        attempt = 0
        delay_s = _RETRY_S
        while True:
            attempt += 1
            try:
                session = await self._session(deadline)
                header = await self._timed(self.capture_budget, capture_s, session, Topic.PERCEPTION_CAPTURE, request)
                scene, _ = decode(header, SceneInfo)
                ask = PlanRequest(scene_id=scene.scene_id, cycle_id=cycle_id, plant_id=plant_id)
                reply = await self._timed(self.plan_budget, plan_s, session, Topic.GRASP_PLAN_REQUEST, ask)
                plan, _ = decode(reply, GraspPlan)
                return plan
            except DependencyUnavailable as exc:
                if time.monotonic() + delay_s >= deadline:
                    raise
                log.warning("cycle %s: planning attempt %d failed (%s); retrying in %.1f s", cycle_id, attempt, exc,
                            delay_s)
                await asyncio.sleep(delay_s)
                # Doubling: a dependency that stays away (grasp refusing plans on a full disk) is
                # not asked fifty times a try, while a router restart is still ridden out at once.
                delay_s = min(delay_s * 2, _RETRY_MAX_S)

    async def _timed(
        self, budget: LearnedBudget, timeout_s: float, session: zenoh.Session, topic: Topic,
        message: CaptureRequest | PlanRequest,
    ) -> bytes:
        """One query within `timeout_s`; its time is learned, a timeout's full wait too (it is
        evidence the step is slower now, and the next attempt then waits longer)."""
        t0 = time.monotonic()
        try:
            reply = await get_one(session, self.node.key(topic), encode(message), timeout_s=timeout_s)
        except DependencyUnavailable:
            waited = time.monotonic() - t0
            if waited >= 0.9 * timeout_s:
                budget.observe(waited)
                log.warning("%s timed out after %.2f s; now %s", budget.name, waited, budget.describe())
            raise
        budget.observe(time.monotonic() - t0)
        payload: bytes = reply.payload
        return payload

    async def _session(self, deadline: float) -> zenoh.Session:
        try:
            return await self.node.connected(timeout_s=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise DependencyUnavailable(
                f"motion is not connected to the zenoh router at {self.node.endpoint}"
            ) from None
