"""Motion's own presence on Zenoh: e-stop requests, state at 5 Hz, outcome delivery, liveliness.

Started by the motion service whenever Zenoh is configured, whatever the plan source. Built on
`shared.zenoh_io.node.ZenohNode`: it connects in the background (motion runs and takes HTTP
e-stops while the router is away), then follows ``…/motion/estop``, publishes
``…/motion/state`` and delivers the outbox's outcomes to grasp's ``…/grasp/outcome``
queryable, which answers only after storing them; each delivered outcome is also put on
``…/motion/outcome`` for other listeners (dashboards). Undelivered outcomes are retried with
backoff: a router restart loses puts, never the outbox.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Protocol

import zenoh

from services.motion.config import MotionSettings
from services.motion.outbox import OutcomeOutbox
from services.motion.schemas import EstopResult, MotionStatus
from shared.errors import BadInput, LeafGraspError
from shared.messages import EstopRequest
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import get_one

__all__ = ["MotionControl", "MotionNode"]

log = logging.getLogger(__name__)

STATE_PERIOD_S = 0.2
_DELIVERY_TIMEOUT_S = 5.0
_IDLE_RECHECK_S = 2.0
_BACKOFF_INITIAL_S, _BACKOFF_MAX_S = 0.2, 5.0


class MotionControl(Protocol):
    """What the node needs of the motion service."""

    def state(self) -> MotionStatus: ...

    async def estop(self, reason: str, *, source: str = "api") -> EstopResult: ...


class MotionNode:
    """`start()` inside the service's loop, `await stop()` before the outbox closes."""

    def __init__(self, settings: MotionSettings, control: MotionControl, outbox: OutcomeOutbox) -> None:
        self.control = control
        self.outbox = outbox
        self.node = ZenohNode(
            service="motion", gantry_id=settings.gantry_id, endpoint=settings.zenoh_connect,
            declare=self._declare, log=log, credentials=settings.zenoh_auth(),
        )
        self.delivered = 0

    def start(self) -> None:
        self.node.start()

    async def stop(self) -> None:
        await self.node.stop()

    async def _declare(self, node: ZenohNode) -> None:
        node.subscribe(node.key(Topic.MOTION_ESTOP), self._on_estop, maxsize=16, name="motion-estop-subscriber")
        node.spawn(self._publish_state(), "motion-state-publisher")
        node.spawn(self._deliver_outcomes(), "motion-outcome-delivery")

    async def _on_estop(self, payload: bytes) -> None:
        # Only a well-formed request stops the machine: the router's access control admits
        # e-stops from the site's operators alone, and noise on the key (a stray or truncated
        # put) must not halt a gantry mid-job. The refusal is logged by the node.
        try:
            request, _ = decode(payload, EstopRequest)
        except LeafGraspError as exc:
            raise BadInput(f"e-stop request refused: payload does not decode as {EstopRequest.SCHEMA} ({exc.message})") from exc
        log.error("e-stop over Zenoh: %s", request.reason)
        await self.control.estop(request.reason, source="zenoh")

    async def _publish_state(self) -> None:
        key = self.node.key(Topic.MOTION_STATE)
        while True:
            try:
                self.node.put(key, encode(self.control.state().to_message()))
            except Exception as exc:  # a state tick must never take the service down
                log.debug("state publish failed: %s", exc)
            await asyncio.sleep(STATE_PERIOD_S)

    async def _deliver_outcomes(self) -> None:
        outcome_key, published_key = self.node.key(Topic.GRASP_OUTCOME), self.node.key(Topic.MOTION_OUTCOME)
        backoff = _BACKOFF_INITIAL_S
        while True:
            try:
                session = await self.node.connected()
                # Cleared before reading: an outcome stored meanwhile sets it again, none waits.
                self.outbox.wakeup.clear()
                for outcome_id, body in await asyncio.to_thread(self.outbox.pending):
                    await get_one(session, outcome_key, body, timeout_s=_DELIVERY_TIMEOUT_S)
                    await asyncio.to_thread(self.outbox.mark_delivered, outcome_id)
                    self.node.put(published_key, body)
                    self.delivered += 1
                backoff = _BACKOFF_INITIAL_S
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.outbox.wakeup.wait(), _IDLE_RECHECK_S)
            except (LeafGraspError, zenoh.ZError) as exc:
                log.warning("outcome delivery to grasp failed (%s); retrying in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(_BACKOFF_MAX_S, backoff * 2)
