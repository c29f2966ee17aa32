"""Heartbeat lease: GRBL has no host watchdog, so motion holds itself when its planner goes quiet.

The job runner renews the lease while it is alive and making progress; if a renewal is late by
more than the period, the expiry callback runs once on the lease thread (by default: the gantry's
own stop, as the e-stop sends it — feed hold + jog cancel, or a soft reset while homing, which grbl
does not pause for — then a report). An expired lease stays expired: motion never resumes
by itself. While the runner waits for a plan it widens the period to the plan source's measured
budget (`stretched`), so a slow machine does not trip the lease but a silent planner still does.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType

from services.motion.errors import LeaseExpired
from services.motion.gantry import GantryController
from shared.errors import DeviceError

__all__ = ["LeaseExpiry", "HeartbeatLease", "hold_motion_on_expiry"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LeaseExpiry:
    name: str
    period_s: float
    late_by_s: float
    renewals: int
    hold_errors: tuple[str, ...] = ()
    hold_action: str = "not sent"  # what the expiry sent the gantry ("soft reset (homing)", ...)


class HeartbeatLease:
    def __init__(
        self, period_s: float, on_expire: Callable[[LeaseExpiry], None], *, name: str = "motion"
    ) -> None:
        if period_s <= 0:
            raise ValueError("lease period must be positive")
        self.period_s = period_s
        self.name = name
        self._on_expire = on_expire
        self._cond = threading.Condition()
        self._last_renewal = 0.0
        self._renewals = 0
        self._running = False
        self._expired = False
        self._thread: threading.Thread | None = None

    @property
    def expired(self) -> bool:
        return self._expired

    @property
    def active(self) -> bool:
        return self._running and not self._expired

    def start(self) -> HeartbeatLease:
        with self._cond:
            if self._running:
                return self
            self._running = True
            self._expired = False
            self._last_renewal = time.monotonic()
        self._thread = threading.Thread(target=self._watch, name=f"lease-{self.name}", daemon=True)
        self._thread.start()
        return self

    def renew(self) -> None:
        with self._cond:
            if self._expired:
                raise LeaseExpired(f"lease {self.name!r} already expired; motion was held")
            self._last_renewal = time.monotonic()
            self._renewals += 1

    @contextlib.contextmanager
    def stretched(self, period_s: float | None) -> Iterator[float]:
        """Within the block the period is at least `period_s` (None: unchanged), counted from now
        (a renewal); afterwards the configured period again, also counted from then."""
        base = self.period_s
        period = base if period_s is None or not period_s > base else float(period_s)
        with self._cond:
            if not self._expired:
                self._last_renewal = time.monotonic()
            self.period_s = period
            self._cond.notify_all()
        if period != base:
            log.info("lease %s: %.3g s while waiting for a plan (configured %.3g s)", self.name, period, base)
        try:
            yield period
        finally:
            with self._cond:
                if not self._expired:
                    self._last_renewal = time.monotonic()
                self.period_s = base
                self._cond.notify_all()

    def release(self) -> None:
        """End the lease normally (job finished); no expiry will fire."""
        with self._cond:
            self._running = False
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    def __enter__(self) -> HeartbeatLease:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()

    def _watch(self) -> None:
        with self._cond:
            while self._running:
                deadline = self._last_renewal + self.period_s
                now = time.monotonic()
                if now >= deadline:
                    self._expired = True
                    info = LeaseExpiry(self.name, self.period_s, now - deadline, self._renewals)
                    break
                self._cond.wait(deadline - now)
            else:
                return
        log.error("lease %s expired (%.3f s late); holding motion", self.name, info.late_by_s)
        try:
            self._on_expire(info)
        except Exception:
            log.exception("lease %s expiry callback failed", self.name)


def hold_motion_on_expiry(
    gantry: GantryController, report: Callable[[LeaseExpiry], None] | None = None
) -> Callable[[LeaseExpiry], None]:
    """The standard expiry action: the gantry's e-stop path (`GantryController.stop`: feed hold +
    jog cancel, escalated to a soft reset while homing, after which homing is required again),
    then `report` (errors included). A feed hold alone would be ignored by grbl in its Home state
    and the homing cycle would finish. Whatever the stop raises is reported, never propagated."""

    def on_expire(info: LeaseExpiry) -> None:
        errors: list[str] = []
        action = "not sent"
        try:
            action = gantry.stop()
        except DeviceError as exc:
            errors.append(f"stop: {exc.message}")
        except Exception as exc:  # a pulled cable surfaces as termios.error: report it, as the e-stop does
            errors.append(f"stop: {type(exc).__name__}: {exc}")
        log.error("lease %s: gantry %s", info.name, action)
        final = LeaseExpiry(info.name, info.period_s, info.late_by_s, info.renewals, tuple(errors), action)
        if report is not None:
            report(final)

    return on_expire
