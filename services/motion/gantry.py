"""The gantry controller interface: what the motion service and job runner call, whatever the driver.

Blocking methods (they wait on serial I/O); async callers run them in worker threads.
`feed_hold`, `jog_cancel` and `stop` only write a real-time byte and return at once, so they are
safe from any thread, an e-stop path included.
"""

from __future__ import annotations

import logging
from abc import abstractmethod
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

from shared.device import Device
from shared.machine.limits import MachinePose
from shared.protocols.grbl import MachineState

__all__ = ["GantryStatus", "GantryEvent", "CommandAck", "GantryListener", "GantryController"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GantryStatus:
    connected: bool
    homed: bool
    state: MachineState | None
    substate: int | None
    position: dict[str, float] = field(default_factory=dict)  # machine coordinates, mm / degrees
    age_s: float = float("inf")  # since the last status report
    alarm_code: int | None = None

    @property
    def moving(self) -> bool:
        return self.state in (MachineState.RUN, MachineState.JOG, MachineState.HOME)


@dataclass(frozen=True)
class GantryEvent:
    """Something worth an operator's attention: connected, disconnected, reconnected, alarm,
    reset, homed, ack_timeout, feed_hold, resume, jog_cancel, gave_up."""

    kind: str
    detail: str
    command_id: str | None = None
    at_monotonic_s: float = 0.0


@dataclass(frozen=True)
class CommandAck:
    """A line the controller accepted (``ok`` means queued, not done). A move a driver sends as
    segments (the grbl driver's bounded queue) is acknowledged by its first segment's ``ok``,
    under the move's command id and its whole line."""

    command_id: str
    line: str
    sent_at_monotonic_s: float
    acked_at_monotonic_s: float


GantryListener = Callable[[GantryEvent], None]


class GantryController(Device):
    """One gantry controller: connect, home, move within limits, hold, report state."""

    def __init__(self) -> None:
        self._listeners: list[GantryListener] = []

    # motion
    @abstractmethod
    def home(self, *, timeout_s: float | None = None, command_id: str | None = None) -> CommandAck: ...

    @abstractmethod
    def move_to(
        self,
        target: MachinePose | Mapping[str, float],
        *,
        feed_mm_per_min: float | None = None,
        rapid: bool = False,
        wait: bool = True,
        timeout_s: float | None = None,
        command_id: str | None = None,
    ) -> CommandAck:
        """Move to an absolute machine target (all of a pose, or some axes by letter)."""

    @abstractmethod
    def move_path(
        self,
        targets: Iterable[MachinePose | Mapping[str, float]],
        *,
        feed_mm_per_min: float,
        timeout_s: float | None = None,
    ) -> list[CommandAck]:
        """Stream many moves (every target checked before the first is sent); returns once all
        are queued. Call `wait_idle` for completion."""

    @abstractmethod
    def jog(
        self, target: Mapping[str, float], *, feed_mm_per_min: float, command_id: str | None = None
    ) -> CommandAck:
        """Start an absolute jog; stop it early with `jog_cancel`."""

    @abstractmethod
    def dwell(self, seconds: float, *, command_id: str | None = None) -> CommandAck:
        """Queue a controller-side pause (G4)."""

    @abstractmethod
    def wait_idle(self, *, timeout_s: float | None = None) -> GantryStatus:
        """Block until everything queued has finished (fresh Idle status, nothing unacknowledged)."""

    # real-time
    @abstractmethod
    def feed_hold(self) -> str: ...

    @abstractmethod
    def resume(self) -> str: ...

    @abstractmethod
    def jog_cancel(self) -> str: ...

    @abstractmethod
    def soft_reset(self, *, timeout_s: float | None = None) -> None: ...

    def stop(self) -> str:
        """Stop all motion now (feed hold + jog cancel); never resumes by itself. Returns what
        was sent. Drivers whose controller ignores a feed hold in some state (grbl while homing)
        override this and escalate."""
        self.feed_hold()
        self.jog_cancel()
        return "feed hold + jog cancel"

    # state
    @abstractmethod
    def status(self) -> GantryStatus: ...

    @property
    def reconnecting(self) -> bool:
        """True while the driver itself is re-opening a lost port (the service then leaves it
        alone); drivers without their own reconnect loop never are."""
        return False

    @property
    def is_homed(self) -> bool:
        return self.status().homed

    def is_moving(self) -> bool:
        return self.status().moving

    def add_listener(self, listener: GantryListener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: GantryListener) -> None:
        self._listeners.remove(listener)

    def _emit(self, event: GantryEvent) -> None:
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:
                # A faulty listener must not break the driver's reader thread.
                log.exception("gantry event listener failed on %s", event.kind)
