"""Motion on Zenoh: plans from the perception and grasp services, outcomes that are never lost,
state at 5 Hz, e-stop requests, liveliness.

The plan source asks `…/perception/capture` (the camera grabs, perceives and publishes the
scene; grasp plans every published scene) and then `…/grasp/plan_request` for the plan of
that cycle. Outcomes go to a durable outbox (SQLite) first and are delivered to grasp's
`…/grasp/outcome` queryable, which answers only after storing them; undelivered outcomes are
retried (a router restart loses puts, never the outbox). Each outcome is also put on
`…/motion/outcome` for other listeners (dashboards).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from services.motion.config import MotionSettings
from services.motion.outcome_sink import FanoutOutcomeSink, OutcomeSink
from services.motion.plan_source import PlanSource
from shared.errors import DependencyUnavailable, LeafGraspError
from shared.messages import CaptureRequest, EstopRequest, GraspOutcome, PlanRequest
from shared.plan import GraspPlan
from shared.scene import CameraPose, SceneInfo
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, key_for
from shared.zenoh_io.liveliness import declare_alive
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import get_one
from shared.zenoh_io.session import client_config, open_session_async

if TYPE_CHECKING:
    from services.motion.service import MotionService

__all__ = ["ZenohPlanSource", "OutcomeOutbox", "zenoh_plan_source"]

logger = logging.getLogger(__name__)

_STATE_PERIOD_S = 0.2


class OutcomeOutbox(OutcomeSink):
    """Outcomes waiting for grasp's acknowledgement, in SQLite so a restart loses none."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("CREATE TABLE IF NOT EXISTS outbox (outcome_id TEXT PRIMARY KEY, body BLOB NOT NULL, "
                         "delivered_at REAL)")
        self.wakeup = asyncio.Event()

    async def emit(self, outcome: GraspOutcome) -> None:
        body = encode(outcome)
        await asyncio.to_thread(self._db.execute, "INSERT OR IGNORE INTO outbox (outcome_id, body) VALUES (?, ?)",
                                (outcome.outcome_id, body))
        self.wakeup.set()

    def pending(self, limit: int = 64) -> list[tuple[str, bytes]]:
        rows = self._db.execute("SELECT outcome_id, body FROM outbox WHERE delivered_at IS NULL ORDER BY rowid "
                                "LIMIT ?", (limit,)).fetchall()
        return [(str(r[0]), bytes(r[1])) for r in rows]

    def mark_delivered(self, outcome_id: str) -> None:
        self._db.execute("UPDATE outbox SET delivered_at = ? WHERE outcome_id = ?", (time.time(), outcome_id))

    def counts(self) -> dict[str, int]:
        total, pending = self._db.execute(
            "SELECT COUNT(*), SUM(delivered_at IS NULL) FROM outbox").fetchone()
        return {"total": int(total or 0), "pending": int(pending or 0)}

    async def aclose(self) -> None:
        self._db.close()


class ZenohPlanSource(PlanSource):
    """A PlanSource over the perception and grasp services; also motion's whole Zenoh presence."""

    name = "zenoh"

    def __init__(self, settings: MotionSettings) -> None:
        self.settings = settings
        self.gantry_id = settings.gantry_id
        self.capture_timeout_s = settings.capture_timeout_s
        self.plan_timeout_s = settings.plan_timeout_s
        self.outbox = OutcomeOutbox(settings.motion_dir() / "outbox.sqlite3")
        self._session: zenoh.Session | None = None
        self._session_lock = asyncio.Lock()
        self._tasks: list[asyncio.Task[Any]] = []
        self._token: Any = None
        self._estop_sub: AsyncSubscriber | None = None
        self.delivered = 0

    def _key(self, topic: str) -> str:
        return key_for(self.gantry_id, topic)

    async def session(self) -> zenoh.Session:
        async with self._session_lock:
            if self._session is None:
                self._session = await open_session_async(client_config(self.settings.zenoh_connect))
                self._token = declare_alive(self._session, self.gantry_id, "motion")
            return self._session

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        request = CaptureRequest(cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose)
        # A router restart takes ~1–2 s; capture and plan request are both safe to repeat, so ride
        # it out within most of the lease instead of failing the job (the lease still bounds it).
        deadline = time.monotonic() + 0.75 * self.settings.lease_period_s
        attempt = 0
        while True:
            attempt += 1
            try:
                session = await self.session()
                # The scene itself goes to grasp over `…/perception/scene`; the capture reply is its
                # header, which names the scene whose plan motion then asks for.
                captured = await get_one(session, self._key(Topic.PERCEPTION_CAPTURE), encode(request),
                                         timeout_s=self.capture_timeout_s)
                header, _ = decode(captured.payload, SceneInfo)
                ask = PlanRequest(scene_id=header.scene_id, cycle_id=cycle_id, plant_id=plant_id)
                reply = await get_one(session, self._key(Topic.GRASP_PLAN_REQUEST), encode(ask),
                                      timeout_s=self.plan_timeout_s)
                plan, _ = decode(reply.payload, GraspPlan)
                return plan
            except DependencyUnavailable as exc:
                if time.monotonic() + 0.5 >= deadline:
                    raise
                logger.warning("cycle %s: planning attempt %d failed (%s); retrying", cycle_id, attempt, exc)
                await asyncio.sleep(0.5)

    async def attach(self, service: MotionService) -> None:
        """Join the running motion service: outcome delivery, state publishing, e-stop, liveliness."""
        if isinstance(service.sink, FanoutOutcomeSink):
            service.sink.sinks.append(self.outbox)
        else:
            service.sink = FanoutOutcomeSink([service.sink, self.outbox])
        self._tasks = [
            asyncio.create_task(self._deliver_outcomes(), name="motion-outcome-delivery"),
            asyncio.create_task(self._publish_state(service), name="motion-state-publisher"),
            asyncio.create_task(self._follow_estop(service), name="motion-estop-subscriber"),
        ]

    async def _deliver_outcomes(self) -> None:
        backoff = 0.2
        while True:
            try:
                session = await self.session()
                for outcome_id, body in await asyncio.to_thread(self.outbox.pending):
                    await get_one(session, self._key(Topic.GRASP_OUTCOME), body, timeout_s=5.0)
                    await asyncio.to_thread(self.outbox.mark_delivered, outcome_id)
                    session.put(self._key(Topic.MOTION_OUTCOME), body)
                    self.delivered += 1
                backoff = 0.2
                self.outbox.wakeup.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.outbox.wakeup.wait(), 2.0)
            except asyncio.CancelledError:
                raise
            except (LeafGraspError, zenoh.ZError) as exc:
                logger.warning("outcome delivery to grasp failed (%s); retrying in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(5.0, backoff * 2)

    async def _publish_state(self, service: MotionService) -> None:
        while True:
            try:
                session = await self.session()
                state = service.state().to_message()
                session.put(self._key(Topic.MOTION_STATE), encode(state))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a state tick must never take the service down
                logger.debug("state publish failed: %s", exc)
            await asyncio.sleep(_STATE_PERIOD_S)

    async def _follow_estop(self, service: MotionService) -> None:
        session = await self.session()
        self._estop_sub = AsyncSubscriber(session, self._key(Topic.MOTION_ESTOP), maxsize=16)
        async for sample in self._estop_sub:
            try:
                request, _ = decode(bytes(sample.payload.to_bytes()), EstopRequest)
                reason = request.reason
            except LeafGraspError:
                reason = "e-stop request (undecodable payload)"  # an e-stop is honoured whatever it says
            logger.error("e-stop over Zenoh: %s", reason)
            await service.estop(reason, source="zenoh")

    async def aclose(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._estop_sub is not None:
            self._estop_sub.close()
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
        await self.outbox.aclose()


def zenoh_plan_source(settings: MotionSettings) -> ZenohPlanSource:
    """Factory for `LEAFGRASP_MOTION_PLAN_SOURCE=services.motion.zenoh_link:zenoh_plan_source`."""
    return ZenohPlanSource(settings)

