"""Pulls labelled samples from every gantry's grasp service into the site dataset, and acknowledges them.

Gantries are discovered by their grasp service's liveliness token (`leafgrasp/*/alive/grasp`).
Per gantry one named task asks `leafgrasp/<g>/grasp/samples` with ``after=<cursor>;limit=<n>``,
stores the page and moves the persisted cursor in one transaction, and only then puts a
`SampleAck` on `leafgrasp/<g>/grasp/samples/ack` (at-least-once: a lost ack or a crash means a
re-sent page, which the sample-id key de-duplicates; the grasp side keeps samples until acked).
Failures (gantry gone, router down, no reply) back off exponentially and retry; nothing is lost.
The grasp services' `ModelStatus` (`leafgrasp/*/grasp/model`) is followed too, so the trainer
can tell which model each gantry serves.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import zenoh

from services.trainer.site_dataset import SiteDataset, StoreResult
from shared.errors import BadInput, LeafGraspError
from shared.messages import ModelStatus, SampleAck, SampleBatch
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, alive_pattern, every_gantry, key_for, parse_alive_key
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import get_one

__all__ = [
    "GRASP_ALIVE_PATTERN",
    "MODEL_STATUS_PATTERN",
    "GantryState",
    "PullerConfig",
    "SamplePuller",
    "ack_key",
]

log = logging.getLogger(__name__)

GRASP_ALIVE_PATTERN = alive_pattern(service="grasp")
MODEL_STATUS_PATTERN = every_gantry(Topic.GRASP_MODEL)


def ack_key(gantry_id: str) -> str:
    """``leafgrasp/<g>/grasp/samples/ack``: where the trainer acknowledges stored samples."""
    return key_for(gantry_id, Topic.GRASP_SAMPLES_ACK)


@dataclass(frozen=True)
class PullerConfig:
    page_size: int = 128
    interval_s: float = 5.0  # between polls of a gantry with nothing new
    timeout_s: float = 10.0  # per page query
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 30.0


@dataclass
class GantryState:
    """What the trainer knows about one gantry (this process's view; cursors live in the DB)."""

    gantry_id: str
    alive: bool = False
    discovered_at: datetime | None = None
    last_pull_at: datetime | None = None  # last successful page
    last_error: str | None = None
    consecutive_failures: int = 0
    pages: int = 0
    samples_pulled: int = 0  # new samples stored since this process started
    duplicates: int = 0
    unlabelled: int = 0
    pull_seconds: float = 0.0  # time spent in page queries + storing (for throughput)
    acked_cursor: int | None = None
    model_status: ModelStatus | None = None

    @property
    def samples_per_s(self) -> float | None:
        return self.samples_pulled / self.pull_seconds if self.pull_seconds > 0 else None


StoredCallback = Callable[[str, StoreResult], None]


class SamplePuller:
    """Follows gantries' liveliness and pulls from each; create and use inside the event loop."""

    def __init__(
        self,
        session: zenoh.Session,
        store: SiteDataset,
        config: PullerConfig | None = None,
        *,
        on_stored: StoredCallback | None = None,
        on_appeared: Callable[[str], None] | None = None,
    ) -> None:
        self.session = session
        self.store = store
        self.config = config or PullerConfig()
        self._on_stored = on_stored
        self._on_appeared = on_appeared
        self._states: dict[str, GantryState] = {}
        self._tasks: dict[str, asyncio.Task[None]] = {}
        self._wake: dict[str, asyncio.Event] = {}
        self._background: list[asyncio.Task[None]] = []
        self._subs: list[AsyncSubscriber] = []
        self._closed = False

    async def start(self) -> None:
        alive = AsyncSubscriber(
            self.session, GRASP_ALIVE_PATTERN, liveliness=True, history=True, maxsize=1024
        )
        status = AsyncSubscriber(self.session, MODEL_STATUS_PATTERN, maxsize=256)
        self._subs = [alive, status]
        self._background = [
            asyncio.create_task(self._follow_alive(alive), name="puller liveliness"),
            asyncio.create_task(self._follow_status(status), name="puller model status"),
        ]

    async def close(self) -> None:
        self._closed = True
        for sub in self._subs:
            sub.close()
        tasks = [*self._background, *self._tasks.values()]
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()

    # ------------------------------------------------------------------ views

    def states(self) -> list[GantryState]:
        return [self._states[g] for g in sorted(self._states)]

    def state(self, gantry_id: str) -> GantryState | None:
        return self._states.get(gantry_id)

    def wake(self, gantry_id: str | None = None) -> None:
        """Poll now instead of at the next interval (one gantry, or all)."""
        for g, event in self._wake.items():
            if gantry_id is None or g == gantry_id:
                event.set()

    # ------------------------------------------------------------------ discovery

    def _state_of(self, gantry_id: str) -> GantryState:
        state = self._states.get(gantry_id)
        if state is None:
            state = self._states[gantry_id] = GantryState(gantry_id)
        return state

    async def _follow_alive(self, sub: AsyncSubscriber) -> None:
        async for sample in sub:
            try:
                gantry_id, service = parse_alive_key(str(sample.key_expr))
                key_for(gantry_id, Topic.GRASP_SAMPLES)  # validates the id as a key chunk
            except ValueError:
                log.warning("ignoring liveliness token %s", sample.key_expr)
                continue
            if service != "grasp":
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                self._appeared(gantry_id)
            else:
                self._vanished(gantry_id)

    def _appeared(self, gantry_id: str) -> None:
        state = self._state_of(gantry_id)
        state.alive = True
        if state.discovered_at is None:
            state.discovered_at = datetime.now(UTC)
        if self._on_appeared is not None:
            try:
                self._on_appeared(gantry_id)
            except Exception:
                log.exception("on_appeared callback failed")
        task = self._tasks.get(gantry_id)
        if task is not None and not task.done():
            return
        log.info("gantry %s discovered; pulling its samples", gantry_id)
        self._wake[gantry_id] = asyncio.Event()
        self._tasks[gantry_id] = asyncio.create_task(self._run_gantry(gantry_id), name=f"pull {gantry_id}")

    def _vanished(self, gantry_id: str) -> None:
        state = self._state_of(gantry_id)
        state.alive = False
        task = self._tasks.pop(gantry_id, None)
        if task is not None:
            task.cancel()
        log.info("gantry %s gone (liveliness token dropped); pulling paused", gantry_id)

    async def _follow_status(self, sub: AsyncSubscriber) -> None:
        async for sample in sub:
            try:
                status, _ = decode(sample.payload.to_bytes(), ModelStatus)
            except BadInput as exc:
                log.warning("bad ModelStatus on %s: %s", sample.key_expr, exc.message)
                continue
            parts = str(sample.key_expr).split("/")
            gantry_id = parts[1] if len(parts) > 1 else status.gantry_id
            self._state_of(gantry_id).model_status = status

    # ------------------------------------------------------------------ pulling

    async def _run_gantry(self, gantry_id: str) -> None:
        state = self._state_of(gantry_id)
        wake = self._wake[gantry_id]
        cfg = self.config
        while not self._closed:
            try:
                more = await self.pull_page(gantry_id)
            except asyncio.CancelledError:
                raise
            except LeafGraspError as exc:
                more = False
                self._failed(state, exc.message)
            except zenoh.ZError as exc:  # the session lost its router, the reply was cut off
                more = False
                self._failed(state, f"zenoh: {exc}")
            except Exception as exc:  # a bug must not end the gantry's pulling silently
                log.exception("pulling from %s failed", gantry_id)
                more = False
                self._failed(state, f"{type(exc).__name__}: {exc}")
            if more:
                continue
            if state.consecutive_failures:
                delay = min(cfg.backoff_max_s, cfg.backoff_initial_s * 2 ** (state.consecutive_failures - 1))
                delay *= random.uniform(0.8, 1.2)  # gantries that failed together retry apart
            else:
                delay = cfg.interval_s
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), delay)
            wake.clear()

    def _failed(self, state: GantryState, message: str) -> None:
        state.consecutive_failures += 1
        state.last_error = message
        level = (
            logging.WARNING
            if state.consecutive_failures in (1, 5) or state.consecutive_failures % 50 == 0
            else logging.DEBUG
        )
        log.log(
            level,
            "pull from %s failed (%d in a row): %s",
            state.gantry_id,
            state.consecutive_failures,
            message,
        )

    async def pull_page(self, gantry_id: str) -> bool:
        """Pull, store and acknowledge one page; True when the gantry says more are waiting."""
        state = self._state_of(gantry_id)
        after = await asyncio.to_thread(self.store.cursor, gantry_id)
        t0 = time.perf_counter()
        reply = await get_one(
            self.session,
            key_for(gantry_id, Topic.GRASP_SAMPLES),
            # "all": the executed plans' other candidates come along (not labels: the gate's
            # off-policy estimate replays a challenger on them; site_dataset.plan_candidates).
            parameters={"after": str(after), "limit": str(self.config.page_size), "include": "all"},
            timeout_s=self.config.timeout_s,
        )
        batch, arrays = decode(reply.payload, SampleBatch)
        if batch.gantry_id != gantry_id:
            raise BadInput(f"samples of {gantry_id} answered by gantry {batch.gantry_id!r}")
        patches = arrays.get("patches")
        if patches is None:
            if batch.samples:
                raise BadInput(
                    f"page from {gantry_id} has {len(batch.samples)} samples but no 'patches' array"
                )
            patches = np.zeros((0, 9, 32, 32), np.float32)
        if batch.next_cursor < after:
            log.warning(
                "gantry %s cursor went back from %d to %d: its sample log restarted; following it "
                "(sample ids de-duplicate anything seen before)",
                gantry_id,
                after,
                batch.next_cursor,
            )
        result = await asyncio.to_thread(
            self.store.store_batch, gantry_id, batch.samples, patches, batch.next_cursor
        )
        # Only now, with the page committed, may the gantry forget it.
        self._ack(gantry_id, result.cursor)
        elapsed = time.perf_counter() - t0
        state.pages += 1
        state.samples_pulled += result.inserted
        state.duplicates += result.duplicates
        state.unlabelled += result.unlabelled
        if batch.samples:
            state.pull_seconds += elapsed
        state.last_pull_at = datetime.now(UTC)
        state.last_error = None
        state.consecutive_failures = 0
        if batch.samples:
            log.info(
                "pulled %d sample(s) from %s (%d new, %d duplicate, %d unlabelled, %d of other score maps)"
                " in %.0f ms; cursor %d",
                len(batch.samples),
                gantry_id,
                result.inserted,
                result.duplicates,
                result.unlabelled,
                result.stale_maps,
                elapsed * 1000,
                result.cursor,
            )
        if self._on_stored is not None:
            try:
                self._on_stored(gantry_id, result)
            except Exception:
                log.exception("on_stored callback failed")
        # `more` without progress would spin: wait for the next interval instead.
        return batch.more and batch.next_cursor > after

    def _ack(self, gantry_id: str, cursor: int) -> None:
        state = self._state_of(gantry_id)
        if cursor <= 0:
            return
        try:
            self.session.put(ack_key(gantry_id), encode(SampleAck(gantry_id=gantry_id, up_to_cursor=cursor)))
        except zenoh.ZError as exc:
            # The cursor is persisted: the next page's ack (or the next poll's) repeats it.
            log.warning("ack to %s failed: %s", gantry_id, exc)
            return
        state.acked_cursor = cursor
