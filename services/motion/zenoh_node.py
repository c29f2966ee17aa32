"""Motion's own presence on Zenoh: e-stop requests, state at 5 Hz, outcome delivery, liveliness.

Started by the motion service whenever Zenoh is configured, whatever the plan source. Built on
`shared.zenoh_io.node.ZenohNode`: it connects in the background (motion runs and takes HTTP
e-stops while the router is away), then follows ``…/motion/estop``, publishes
``…/motion/state`` and delivers the outbox's outcomes to grasp's ``…/grasp/outcome``
queryable, which answers only after storing them; each delivered outcome is also put on
``…/motion/outcome`` for other listeners (dashboards). Undelivered outcomes are retried with
backoff, each on its own (one failing row never holds back the rows after it); rows grasp
refuses repeatedly are dead-lettered (`outbox.py`): a router restart loses puts, never the outbox.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
from datetime import UTC, datetime
from typing import Protocol

import zenoh

from services.motion.config import MotionSettings
from services.motion.gantry_claim import DuplicateGantry, GantryClaim, claim_gantry, new_rank
from services.motion.outbox import OutcomeOutbox
from services.motion.schemas import EstopResult, MotionStatus
from shared.budget import LearnedBudget
from shared.errors import BadInput, DependencyUnavailable, LeafGraspError
from shared.messages import EstopDeviceStatus, EstopReport, EstopRequest
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import get_one

__all__ = ["DuplicateGantry", "MotionControl", "MotionNode"]

log = logging.getLogger(__name__)

STATE_PERIOD_S = 0.2
_IDLE_RECHECK_S = 2.0
_BACKOFF_INITIAL_S, _BACKOFF_MAX_S = 0.2, 5.0


class MotionControl(Protocol):
    """What the node needs of the motion service."""

    def state(self) -> MotionStatus: ...

    async def estop(self, reason: str, *, source: str = "api") -> EstopResult: ...

    def refuse_start(self, message: str) -> None:
        """Another motion service holds this gantry id: stop (the process exits 2)."""


class MotionNode:
    """`start()` inside the service's loop, `await stop()` before the outbox closes."""

    def __init__(self, settings: MotionSettings, control: MotionControl, outbox: OutcomeOutbox) -> None:
        self.control = control
        self.outbox = outbox
        self.gantry_id = settings.gantry_id
        # Taken once per process: a reconnect must not move this instance behind a newer one.
        self.rank = new_rank()
        self.claim: GantryClaim | None = None
        self.node = ZenohNode(
            service="motion", gantry_id=settings.gantry_id, endpoint=settings.zenoh_connect,
            declare=self._declare, log=log, http_url=settings.advertised_http_url(),
            credentials=settings.zenoh_auth(),
        )
        self.delivered = 0
        self.dead_lettered = 0
        # How long one outcome delivery may wait for grasp's confirmation (it answers after its
        # SQLite commit): learned from the round trips seen here, as the capture and plan waits
        # are; a timed-out delivery is only retried, so the floor just keeps retries sparse.
        self.delivery_budget = LearnedBudget(
            "outcome delivery", floor_s=settings.delivery_timeout_s, initial_s=settings.delivery_timeout_s,
            headroom=settings.budget_headroom,
            ceiling_s=max(settings.delivery_timeout_s, settings.delivery_timeout_max_s),
        )

    def start(self) -> None:
        self.node.start()

    async def stop(self) -> None:
        await self.node.stop()
        claim, self.claim = self.claim, None
        if claim is not None:
            claim.release()  # after the alive token (the node's stop): nobody sees a gap between them

    async def _declare(self, node: ZenohNode) -> None:
        await self._refuse_duplicate(node)
        node.subscribe(node.key(Topic.MOTION_ESTOP), self._on_estop, maxsize=16, name="motion-estop-subscriber")
        node.spawn(self._publish_state(), "motion-state-publisher")
        node.spawn(self._deliver_outcomes(), "motion-outcome-delivery")

    async def _on_estop(self, payload: bytes) -> None:
        # Only a well-formed request stops the machine: the router's access control admits
        # e-stops from the site's operators alone, and noise on the key (a stray or truncated
        # put) must not halt a gantry mid-job. The refusal is logged by the node, which goes on
        # following the key.
        try:
            request, _ = decode(payload, EstopRequest)
        except LeafGraspError as exc:
            raise BadInput(
                f"e-stop request refused: payload does not decode as {EstopRequest.SCHEMA} ({exc.message})"
            ) from exc
        reason = request.reason
        log.error("e-stop over Zenoh: %s", reason)
        try:
            result = await self.control.estop(reason, source="zenoh")
        except Exception:
            # `estop` latches before it can fail; whatever went wrong after, the follower must
            # live on to honour the next e-stop.
            log.exception("e-stop over Zenoh: the e-stop raised (the service is latched)")
            return
        if result.errors:
            log.error("e-stop over Zenoh done with errors: %s", "; ".join(result.errors))

    def publish_estop_result(self, result: EstopResult, source: str) -> bool:
        """Put what an e-stop did on ``…/motion/estop/result`` (False while not connected):
        the Zenoh side's answer, as the HTTP response is the HTTP side's."""
        report = EstopReport(
            gantry_id=self.gantry_id,
            reason=result.reason,
            source=source,
            estopped=result.estopped,
            devices=[EstopDeviceStatus(**d.model_dump()) for d in result.devices],
            errors=list(result.errors),
            total_ms=result.total_ms,
            job_id=result.job_id,
            at=datetime.now(UTC),
        )
        if not self.node.ready:
            return False
        return self.node.put(self.node.key(Topic.MOTION_ESTOP_RESULT), encode(report))

    async def _refuse_duplicate(self, node: ZenohNode) -> None:
        """Before this node declares anything: another motion service alive (or starting) under
        our gantry id means two processes would drive one gantry's key space (e-stops, plans,
        outcomes). `claim_gantry` settles it even for two that start at the same instant; the
        loser tells the service (it exits 2) and raises so that nothing is declared."""
        session = node.session
        assert session is not None
        try:
            self.claim = await claim_gantry(session, self.gantry_id, self.rank)
        except DuplicateGantry as exc:
            log.critical("%s", exc.message)
            self.control.refuse_start(exc.message)
            raise

    async def _publish_state(self) -> None:
        key = self.node.key(Topic.MOTION_STATE)
        while True:
            try:
                self.node.put(key, encode(self.control.state().to_message()))
            except Exception as exc:  # a state tick must never take the service down
                log.debug("state publish failed: %s", exc)
            await asyncio.sleep(STATE_PERIOD_S)

    async def _deliver_outcomes(self) -> None:
        """Deliver every pending outcome; each row on its own: one that fails waits out its own
        backoff while the rows after it go on. A timeout (grasp or the router away) is retried
        for ever; an error reply (grasp refused it) counts towards the dead letter."""
        outcome_key, published_key = self.node.key(Topic.GRASP_OUTCOME), self.node.key(Topic.MOTION_OUTCOME)
        retry_at: dict[str, float] = {}  # outcome_id → monotonic time of its next try
        backoff_s: dict[str, float] = {}
        loop = asyncio.get_running_loop()
        while True:
            try:
                session = await self.node.connected()
                # Cleared before reading: an outcome stored meanwhile sets it again, none waits.
                self.outbox.wakeup.clear()
                rows = await asyncio.to_thread(self.outbox.pending)
                live = {outcome_id for outcome_id, _ in rows}
                for gone in [k for k in retry_at if k not in live]:
                    retry_at.pop(gone, None)
                    backoff_s.pop(gone, None)
                for outcome_id, body in rows:
                    if retry_at.get(outcome_id, 0.0) > loop.time():
                        continue
                    error, refused = await self._deliver_one(session, outcome_key, body)
                    if error is not None:
                        self._back_off(outcome_id, retry_at, backoff_s, loop.time())
                        dead = refused and await asyncio.to_thread(self.outbox.refused, outcome_id, error)
                        self.dead_lettered += int(dead)
                        log.warning("outcome %s %s (%s)%s; next try in %.1f s", outcome_id,
                                    "refused by grasp" if refused else "not delivered", error,
                                    "; dead-lettered" if dead else "", backoff_s[outcome_id])
                        continue
                    await asyncio.to_thread(self.outbox.confirm, outcome_id)
                    retry_at.pop(outcome_id, None)
                    backoff_s.pop(outcome_id, None)
                    self.node.put(published_key, body)
                    self.delivered += 1
                wait_s = _IDLE_RECHECK_S
                if retry_at:
                    wait_s = max(0.05, min(wait_s, min(retry_at.values()) - loop.time()))
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.outbox.wakeup.wait(), wait_s)
            except (LeafGraspError, zenoh.ZError, sqlite3.Error) as exc:
                log.warning("outcome delivery failed (%s); retrying in %.1f s", exc, _BACKOFF_MAX_S)
                await asyncio.sleep(_BACKOFF_MAX_S)

    async def _deliver_one(self, session: zenoh.Session, key: str, body: bytes) -> tuple[str | None, bool]:
        """(None, False) once grasp confirmed; (error, refused) otherwise. `refused`: grasp
        rejected this outcome itself (a 4xx error reply), which counts towards the dead letter;
        a timeout, the router away or grasp's own fault (5xx, its disk full) is only retried.
        The wait is `delivery_budget`'s; each confirmed round trip (and a full timed-out wait)
        is learned."""
        budget = self.delivery_budget
        timeout_s = budget.timeout_s
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        try:
            await get_one(session, key, body, timeout_s=timeout_s)
        except (DependencyUnavailable, zenoh.ZError) as exc:
            waited = loop.time() - t0
            if waited >= 0.9 * timeout_s:  # a timeout, not the router away: the step is slower now
                budget.observe(waited)
                log.warning("outcome delivery timed out after %.2f s; now %s", waited, budget.describe())
            return str(exc), False
        except LeafGraspError as exc:
            return f"{exc.code}: {exc.message}", exc.http_status < 500
        budget.observe(loop.time() - t0)
        return None, False

    @staticmethod
    def _back_off(outcome_id: str, retry_at: dict[str, float], backoff_s: dict[str, float], now: float) -> None:
        delay = min(_BACKOFF_MAX_S, backoff_s.get(outcome_id, _BACKOFF_INITIAL_S / 2) * 2)
        backoff_s[outcome_id] = delay
        retry_at[outcome_id] = now + delay
