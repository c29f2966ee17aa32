"""grblHAL gantry driver over a serial port (pyserial): handshake, streaming, status, safety.

Protocol rules kept here: send-response for settings and homing; character counting within the
controller's reported RX buffer for motion; ``ok`` means queued and completion comes from a fresh
Idle status; status, feed hold, resume, reset and jog cancel are real-time bytes. Push lines
(status, ``[MSG:…]``, ``ALARM:``) are never taken for acknowledgements, and a line whose ``ok``
is lost is never sent twice. Safety: no motion before homing, none outside `WorkspaceLimits`,
none on a status older than `status_max_age_s`; an alarm, an unexpected reset or a lost port
fails whatever is in flight and leaves the machine unhomed.

Bounded queue: grbl has no host watchdog, so a line it accepted runs to its end even after the
host died. Moves are therefore streamed as segments of at most `max_segment_mm`, and a segment is
sent only while the travel queued ahead of the reported position stays within
`max_queued_travel_mm` (see `grbl_stream`): a host that dies leaves at most that much behind.

Threads: a reader (dispatches every line, reconnects after a port loss), a status poller and a
streamer (sends the segments of queued moves; it dies with the process, which is the point).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import termios
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import cast

import serial
from pydantic import BaseModel, ConfigDict, Field

from services.motion.errors import ControllerReset, GrblAlarm, GrblCommandError, MotionHeld
from services.motion.gantry import CommandAck, GantryController, GantryEvent, GantryStatus
from services.motion.grbl_stream import Segment, queued_travel, split_move
from shared.errors import BadInput, DeviceError, DeviceNotConnected, DeviceTimeout, UnsafeCommand
from shared.machine.limits import MachinePose, WorkspaceLimits
from shared.protocols import grbl
from shared.protocols.grbl import MachineState

__all__ = ["GrblConfig", "GrblDriver"]

log = logging.getLogger(__name__)


class GrblConfig(BaseModel):
    model_config = ConfigDict(frozen=True)

    port: str
    baudrate: int = 115200
    limits: WorkspaceLimits = WorkspaceLimits()
    axes: str = Field(default=grbl.AXES, description="axis letters this machine must have")
    max_feed_mm_per_min: float = Field(default=20000.0, gt=0)
    default_feed_mm_per_min: float = Field(default=3000.0, gt=0)
    # A board that resets when the port opens prints its banner by itself; one that does not is
    # given a soft reset after this long.
    banner_wait_s: float = Field(default=1.5, ge=0)
    reset_banner_timeout_s: float = Field(default=2.0, gt=0)
    command_timeout_s: float = Field(default=5.0, gt=0)
    homing_timeout_s: float = Field(default=120.0, gt=0)
    motion_timeout_s: float = Field(default=300.0, gt=0)
    status_poll_hz: float = Field(default=5.0, gt=0, le=5.0)
    status_max_age_s: float = Field(default=2.0, gt=0)
    rx_buffer_fallback_bytes: int = Field(default=127, ge=16)
    max_line_chars: int = Field(default=80, ge=16)
    reconnect_attempts: int | None = Field(
        default=None, ge=0, description="None: keep trying forever (a cable can come back any time)"
    )
    reconnect_backoff_initial_s: float = Field(default=0.1, gt=0)
    reconnect_backoff_max_s: float = Field(default=2.0, gt=0)
    command_id_prefix: str = "grbl"
    # What a dead host can leave the controller to run. The driver's fastest feed (travel moves,
    # 15000 mm/min = 250 mm/s) must not starve between 5 Hz status reports: after a top-up at
    # least W - L is queued, 0.2 s of travel (50 mm) later W - L - 50 must still cover grbl's
    # stopping distance v²/2a = 250² / (2 × 500 mm/s², the twin's $120) = 62.5 mm or its planner
    # slows the machine down; a further 0.2 s of margin for a late report under load: W - L ≥
    # 162.5 mm. With four segments (L = W / 4) that is W ≥ 217 mm: 240 mm and 60 mm segments.
    # At 20000 mm/min (333 mm/s, the feed limit) a real grbl would dip a little between reports.
    max_queued_travel_mm: float = Field(
        default=240.0, gt=0, description="most travel sent but not yet executed (mm; degrees count as mm)"
    )
    max_segment_mm: float = Field(default=60.0, gt=0, description="longest line a move is sent as")


@dataclass(eq=False)
class _Pending:
    """One line sent and not yet answered; entries are answered strictly in send order."""

    command_id: str
    line: str
    nbytes: int
    done: threading.Event = field(default_factory=threading.Event)
    result: grbl.GrblLine | DeviceError | None = None
    responses: list[grbl.GrblLine] = field(default_factory=list)
    sent_at: float = 0.0
    acked_at: float = 0.0
    abandoned: bool = False
    epoch: int = 0
    acked_status_seq: int = -1  # status reports received before this line's answer

    def finish(self, result: grbl.GrblLine | DeviceError, now: float) -> None:
        if not self.done.is_set():
            self.result = result
            self.acked_at = now
            self.done.set()


@dataclass(eq=False)
class _Stream:
    """One call's segments, sent in order by the streamer thread."""

    segments: list[Segment]
    deadline: float
    epoch: int
    sent: int = 0  # segments sent so far
    error: DeviceError | None = None
    finished: bool = False  # every segment sent and acknowledged, or `error`


class GrblDriver(GantryController):
    """A grblHAL controller on `config.port`. Use `connect()` / `close()` or a `with` block."""

    def __init__(
        self, config: GrblConfig, *, serial_factory: Callable[[GrblConfig], serial.Serial] | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self._serial_factory = serial_factory or _open_serial
        self._serial: serial.Serial | None = None
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._queue_lock = threading.Lock()  # one move at a time is split from the planned end
        self._write_lock = threading.Lock()
        self._closing = threading.Event()
        self._reader: threading.Thread | None = None
        self._poller: threading.Thread | None = None
        self._streamer: threading.Thread | None = None
        self._rx_buf = bytearray()
        self._ids = itertools.count(1)
        # Everything below is guarded by _cond.
        self._pending: deque[_Pending] = deque()
        self._in_flight_bytes = 0
        self._rx_budget = config.rx_buffer_fallback_bytes
        self._planner_blocks: int | None = None
        self._controller_axes = ""
        self._settings: dict[int, str] = {}
        self._link_up = False
        self._homed = False
        self._alarm: int | None = None
        self._status: grbl.StatusReport | None = None
        self._status_at = -math.inf
        self._status_seq = 0
        self._homed_seq = 0
        self._epoch = 0  # bumped by every alarm, reset and port loss: waiters see it and stop
        self._last_submit_epoch = 0
        self._interruption: DeviceError | None = None
        self._expect_banner = False
        self._needs_resync = False
        self._last_ack_status_seq = 0
        # Streaming (guarded by _cond): moves waiting for the streamer, segments sent and not yet
        # behind the machine, and where the last move queued ends (None: ask the controller).
        self._streams: deque[_Stream] = deque()
        self._in_flight_segments: deque[Segment] = deque()
        self._planned_end: tuple[float, ...] | None = None
        self._stream_error: DeviceError | None = None
        self.reconnect_attempt = 0  # > 0 while the reader is reconnecting after a lost port

    # ---- lifecycle -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._link_up and not self._closing.is_set()

    @property
    def reconnecting(self) -> bool:
        return self.reconnect_attempt > 0 and not self._closing.is_set()

    @property
    def rx_budget_bytes(self) -> int:
        """Characters the driver lets be in flight (the controller's RX buffer size minus one)."""
        return self._rx_budget

    @property
    def settings(self) -> dict[int, str]:
        with self._cond:
            return dict(self._settings)

    def connect(self) -> None:
        if self.is_connected:
            return
        self._stop_threads()  # a reader that gave up reconnecting, and its poller
        self._closing.clear()
        ser = self._open()
        try:
            self._handshake(ser)
        except BaseException:
            _close_quietly(ser)
            raise
        with self._cond:
            self._serial = ser
            self._link_up = True
        self._reader = threading.Thread(target=self._reader_main, name="grbl-reader", daemon=True)
        self._poller = threading.Thread(target=self._poller_main, name="grbl-status-poller", daemon=True)
        self._streamer = threading.Thread(target=self._streamer_main, name="grbl-streamer", daemon=True)
        self._reader.start()
        self._poller.start()
        self._streamer.start()
        self._emit_event("connected", f"{self.config.port}: rx budget {self._rx_budget} bytes")

    def close(self) -> None:
        self._closing.set()
        with self._cond:
            self._link_up = False
            self._fail_pending_locked(DeviceNotConnected("gantry driver closed"))
            self._fail_streams_locked(DeviceNotConnected("gantry driver closed"))
            self._cond.notify_all()
            ser, self._serial = self._serial, None
        if ser is not None:
            with self._write_lock:
                _close_quietly(ser)
        self._stop_threads()

    def _stop_threads(self) -> None:
        self._closing.set()
        current = threading.current_thread()
        with self._cond:
            self._cond.notify_all()  # the streamer waits on it
        for thread in (self._reader, self._poller, self._streamer):
            if thread is not None and thread is not current:
                thread.join(timeout=3.0)
        self._reader = self._poller = self._streamer = None

    # ---- state -----------------------------------------------------------------------------

    def status(self) -> GantryStatus:
        with self._cond:
            st = self._status
            return GantryStatus(
                connected=self.is_connected,
                homed=self._homed,
                state=None if st is None else st.state,
                substate=None if st is None else st.substate,
                position={} if st is None else (st.position(self._controller_axes or self.config.axes) or {}),
                age_s=time.monotonic() - self._status_at,
                alarm_code=self._alarm,
            )

    # ---- motion ----------------------------------------------------------------------------

    def home(self, *, timeout_s: float | None = None, command_id: str | None = None) -> CommandAck:
        with self._cond:
            latched = self._alarm is not None
        if latched:
            # After a limit alarm grbl ignores everything but a reset.
            self.soft_reset()
        entry = self._submit("$H", command_id=command_id)
        ack = self._await(entry, timeout_s or self.config.homing_timeout_s)
        with self._cond:
            if self._epoch != entry.epoch:
                raise self._interruption or ControllerReset("gantry interrupted right after homing")
            self._homed = True
            self._alarm = None
            self._planned_end = None
            self._stream_error = None
            # Reports from before this ok still show the pre-homing Alarm state; ignore them.
            self._homed_seq = self._status_seq
        # Units and distance mode are modal and a reset restores the defaults; set them anyway.
        self._await(self._submit("G21 G90"), self.config.command_timeout_s)
        log.info("gantry homed (command %s)", ack.command_id)
        self._emit_event("homed", "homing cycle complete", ack.command_id)
        return ack

    def write_setting(self, number: int, value: str | float, *, command_id: str | None = None) -> CommandAck:
        """``$N=V`` (send-response; grbl accepts it only when idle or in alarm)."""
        text = value if isinstance(value, str) else grbl.format_number(float(value))
        if not text or any(c in text for c in "\r\n$=") or not 0 <= number <= 999:
            raise BadInput(f"bad grbl setting ${number}={value!r}")
        ack = self._await(
            self._submit(f"${number}={text}", command_id=command_id), self.config.command_timeout_s
        )
        with self._cond:
            self._settings[number] = text
        log.info("gantry setting $%d=%s (command %s)", number, text, ack.command_id)
        return ack

    def unlock(self, *, command_id: str | None = None) -> CommandAck:
        """``$X``: leave the alarm state without homing (motion stays refused until homed)."""
        return self._await(self._submit("$X", command_id=command_id), self.config.command_timeout_s)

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
        """The controller gets the move as segments (see the module docstring); the ack is the
        first segment's, under the move's command id and line. wait=False returns once that one
        is queued: the streamer thread sends the rest, within `max_queued_travel_mm`."""
        axes = _axes_of(target)
        feed = self.config.default_feed_mm_per_min if feed_mm_per_min is None else feed_mm_per_min
        self._check_motion(axes, feed)
        cid = command_id or self._next_id()
        deadline = time.monotonic() + (timeout_s or self.config.motion_timeout_s)
        stream = self._queue_stream([(axes, self._motion_line(axes, feed, rapid), cid)], feed, rapid, deadline)
        try:
            first = self._await_sent(stream, 0, deadline)
            ack = self._await(first, self.config.command_timeout_s)
        except MotionHeld:
            raise  # the streamer keeps the rest of the move for a resume
        except DeviceError as exc:
            self._abandon_stream(stream, exc)
            raise
        ack = CommandAck(cid, stream.segments[-1].line, ack.sent_at_monotonic_s, ack.acked_at_monotonic_s)
        if wait:
            self.wait_idle(timeout_s=timeout_s)
        return ack

    def move_path(
        self,
        targets: Iterable[MachinePose | Mapping[str, float]],
        *,
        feed_mm_per_min: float,
        timeout_s: float | None = None,
    ) -> list[CommandAck]:
        """One ack per target (its first segment's, under the target's line); returns once the
        last segment is queued, which with the bounded queue is near the path's end. A hold seen
        meanwhile raises `MotionHeld` (the streamer keeps the rest for a resume)."""
        moves = [_axes_of(t) for t in targets]
        for axes in moves:
            self._check_motion(axes, feed_mm_per_min)
        if not moves:
            return []
        deadline = time.monotonic() + (timeout_s or self.config.motion_timeout_s)
        planned = [(axes, self._motion_line(axes, feed_mm_per_min, False), self._next_id()) for axes in moves]
        stream = self._queue_stream(planned, feed_mm_per_min, False, deadline)
        try:
            self._await_sent(stream, len(stream.segments) - 1, deadline)
            acks: list[CommandAck] = []
            for _axes, line, cid in planned:
                mine = [s for s in stream.segments if s.command_id == cid or s.command_id.startswith(cid + ".")]
                first = self._await(mine[0].entry, max(0.0, deadline - time.monotonic()))
                for seg in mine[1:]:
                    self._await(seg.entry, max(0.0, deadline - time.monotonic()))
                acks.append(CommandAck(cid, line, first.sent_at_monotonic_s, first.acked_at_monotonic_s))
        except MotionHeld:
            raise  # the streamer keeps the rest of the move for a resume
        except DeviceError as exc:
            self._abandon_stream(stream, exc)
            raise
        return acks

    def jog(
        self, target: Mapping[str, float], *, feed_mm_per_min: float, command_id: str | None = None
    ) -> CommandAck:
        axes = _axes_of(target)
        self._check_motion(axes, feed_mm_per_min)
        line = f"$J=G90 G21 {grbl.format_axis_words(axes)} F{grbl.format_number(feed_mm_per_min, 1)}"
        self._await_streams_sent(time.monotonic() + self.config.command_timeout_s)
        with self._cond:
            self._planned_end = None  # a jog may be cancelled anywhere on its way
        return self._await(self._submit(line, command_id=command_id), self.config.command_timeout_s)

    def dwell(self, seconds: float, *, command_id: str | None = None) -> CommandAck:
        """Queue ``G4 P<seconds>``; grbl acknowledges it when the dwell has ended."""
        if not (math.isfinite(seconds) and 0 <= seconds <= 60):
            raise BadInput(f"dwell must be 0..60 s, got {seconds}")
        self._check_state_for_motion()
        deadline = time.monotonic() + self.config.motion_timeout_s
        self._await_streams_sent(deadline)  # after the moves queued before it, as grbl would
        entry = self._submit(f"G4 P{grbl.format_number(seconds, 3)}", command_id=command_id)
        return self._await(entry, max(0.0, deadline - time.monotonic()))

    def wait_idle(self, *, timeout_s: float | None = None) -> GantryStatus:
        deadline = time.monotonic() + (timeout_s or self.config.motion_timeout_s)
        with self._cond:
            # Compare with the epoch of the last line queued, not of this call: a reset that
            # landed just before the call still lost that work.
            seq0, epoch0 = self._status_seq, self._last_submit_epoch
            while True:
                if self._epoch != epoch0:
                    raise self._interruption or ControllerReset("gantry controller was interrupted")
                if not self._link_up:
                    raise DeviceNotConnected("gantry not connected")
                if self._stream_error is not None:
                    error, self._stream_error = self._stream_error, None
                    raise error
                st = self._status
                # Only a report that arrived after this call began counts: an older Idle may
                # predate the moves just queued. Nor one from before the last answer: the
                # streamer may have sent a segment after it.
                if st is not None and self._status_seq > max(seq0, self._last_ack_status_seq):
                    if st.state == MachineState.ALARM:
                        # No latched ALARM:N means the homing lock: grblHAL's alarm 11.
                        code = 11 if self._alarm is None else self._alarm
                        raise GrblAlarm(code, grbl.alarm_text(code))
                    if st.state in (MachineState.HOLD, MachineState.DOOR):
                        raise MotionHeld(f"motion held ({st.state.value}); resume or cancel explicitly")
                    if st.state == MachineState.IDLE and not self._pending and not self._streams:
                        break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    state = "no status" if st is None else st.state.value
                    raise DeviceTimeout(f"gantry not idle within {timeout_s}s (state {state})")
                self._cond.wait(remaining)
        return self.status()

    # ---- real-time -------------------------------------------------------------------------

    def feed_hold(self) -> str:
        return self._realtime(grbl.FEED_HOLD, "feed_hold")

    def resume(self) -> str:
        return self._realtime(grbl.CYCLE_START, "resume")

    def jog_cancel(self) -> str:
        return self._realtime(grbl.JOG_CANCEL, "jog_cancel")

    def stop(self) -> str:
        """E-stop: feed hold + jog cancel, or a soft reset (0x18) while homing: grbl ignores a
        feed hold in its Home state and would finish the cycle. The reset aborts homing with
        ALARM:6 and leaves the machine in alarm, unhomed: homing is required again. Writes real-
        time bytes only and returns at once (the banner is awaited by nobody; the reader takes
        it as expected)."""
        if self.homing_in_progress():
            with self._cond:
                self._expect_banner = True
            try:
                self._realtime(grbl.SOFT_RESET, "soft_reset")
            except DeviceError:
                with self._cond:
                    self._expect_banner = False
                raise
            log.error("gantry e-stop during homing: soft reset sent; homing required")
            self._emit_event("estop_reset", "soft reset during homing (grbl ignores feed hold in Home)")
            return "soft reset (homing)"
        return super().stop()

    def homing_in_progress(self) -> bool:
        """A ``$H`` is unanswered or the last report says Home."""
        with self._cond:
            if any(e.line == "$H" for e in self._pending):
                return True
            return self._status is not None and self._status.state == MachineState.HOME

    def soft_reset(self, *, timeout_s: float | None = None) -> None:
        """Ctrl-X: the controller flushes everything and restarts; homing is lost."""
        with self._cond:
            epoch0 = self._epoch
            self._expect_banner = True
        try:
            command_id = self._realtime(grbl.SOFT_RESET, "soft_reset")
        except DeviceError:
            with self._cond:
                self._expect_banner = False
            raise
        deadline = time.monotonic() + (timeout_s or self.config.reset_banner_timeout_s)
        with self._cond:
            while self._expect_banner:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._link_up:
                    self._expect_banner = False
                    raise DeviceTimeout(f"no banner after soft reset {command_id}")
                self._cond.wait(remaining)
        log.info("gantry soft reset done (epoch %d → %d); homing required", epoch0, self._epoch)
        self._wait_fresh_status(self.config.command_timeout_s)

    def _realtime(self, byte: bytes, kind: str) -> str:
        command_id = self._next_id()
        self._write(byte)
        log.info("gantry %s sent (command %s)", kind, command_id)
        if kind != "soft_reset":
            self._emit_event(kind, f"real-time {byte!r}", command_id)
        return command_id

    # ---- checks ----------------------------------------------------------------------------

    def _check_state_for_motion(self) -> None:
        with self._cond:
            if not self._link_up:
                raise DeviceNotConnected("gantry not connected")
            if not self._homed:
                raise UnsafeCommand("gantry is not homed; home it before any motion")
            if self._alarm is not None:
                raise UnsafeCommand(f"gantry in ALARM:{self._alarm}; reset and home first")
            st = self._status
            if st is not None and st.state == MachineState.ALARM and self._status_seq > self._homed_seq:
                raise UnsafeCommand("gantry controller is in alarm; home first")
            age = time.monotonic() - self._status_at
            if age > self.config.status_max_age_s:
                raise UnsafeCommand(
                    f"gantry status is {age:.1f}s old (limit {self.config.status_max_age_s}s)"
                )

    def _check_motion(self, axes: Mapping[str, float], feed_mm_per_min: float) -> None:
        if not axes:
            raise BadInput("a move needs at least one axis target")
        if not (math.isfinite(feed_mm_per_min) and 0 < feed_mm_per_min <= self.config.max_feed_mm_per_min):
            raise UnsafeCommand(
                f"feed {feed_mm_per_min} mm/min outside 0..{self.config.max_feed_mm_per_min} mm/min"
            )
        self.config.limits.check(axes)
        known = self._controller_axes or self.config.axes
        missing = [a for a in axes if a not in known]
        if missing:
            raise UnsafeCommand(f"controller has no axis {''.join(missing)} (axes {known})")
        self._check_state_for_motion()

    def _motion_line(self, axes: Mapping[str, float], feed: float, rapid: bool) -> str:
        words = grbl.format_axis_words(axes)
        if rapid:
            return f"G90 G0 {words}"
        return f"G90 G1 {words} F{grbl.format_number(feed, 1)}"

    def _line_from_words(self, words: str, feed: float, rapid: bool) -> str:
        return f"G90 G0 {words}" if rapid else f"G90 G1 {words} F{grbl.format_number(feed, 1)}"

    # ---- streaming (bounded queue) ---------------------------------------------------------

    def _queue_stream(
        self, moves: list[tuple[dict[str, float], str, str]], feed: float, rapid: bool, deadline: float
    ) -> _Stream:
        """Split `moves` (target, its line, its command id) from where the last queued move ends
        and hand them to the streamer."""
        axes = self._controller_axes or self.config.axes
        with self._queue_lock:
            start = self._planned_start(axes, deadline)
            segments: list[Segment] = []
            for target, line, cid in moves:
                segs = split_move(
                    start,
                    target,
                    axes=axes,
                    max_segment_mm=min(self.config.max_segment_mm, self.config.max_queued_travel_mm),
                    line_for=lambda words: self._line_from_words(words, feed, rapid),
                    final_line=line,
                    command_id=cid,
                )
                segments += segs
                start = segs[-1].end
            with self._cond:
                stream = _Stream(segments, deadline, self._epoch)
                self._streams.append(stream)
                self._planned_end = start
                self._cond.notify_all()
        return stream

    def _planned_start(self, axes: str, deadline: float) -> tuple[float, ...]:
        with self._cond:
            if self._planned_end is not None and len(self._planned_end) == len(axes):
                return self._planned_end
            seq0 = max(self._status_seq, self._last_ack_status_seq)
        # Unknown after homing, a jog or an interruption: ask now rather than wait for a poll.
        self._write(grbl.STATUS_QUERY)
        with self._cond:
            while self._status_seq <= seq0 or self._status is None:
                remaining = min(deadline, time.monotonic() + self.config.command_timeout_s) - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout("no gantry status report to plan the move from")
                self._cond.wait(remaining)
            position = self._status.position(axes)
            if position is None:
                raise DeviceError("gantry status reports carry no machine position (MPos); cannot stream")
            return grbl.positions_to_tuple(position, axes)

    def _await_sent(self, stream: _Stream, index: int, deadline: float) -> _Pending:
        """Wait until segment `index` of `stream` is sent; a hold seen meanwhile raises."""
        with self._cond:
            seq0 = self._status_seq
            while True:
                entry = stream.segments[index].entry
                if entry is not None:
                    return cast(_Pending, entry)
                if stream.error is not None:
                    self._consume_stream_error_locked(stream)
                    raise stream.error
                self._raise_if_held_locked(seq0)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout(f"gantry move {stream.segments[index].command_id} not sent within its budget")
                self._cond.wait(remaining)

    def _await_streams_sent(self, deadline: float) -> None:
        """Lines other than moves go after every segment queued before them."""
        with self._cond:
            seq0 = self._status_seq
            while any(s.sent < len(s.segments) for s in self._streams):
                self._raise_if_held_locked(seq0)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout("queued gantry moves not sent within the budget")
                self._cond.wait(remaining)

    def _raise_if_held_locked(self, seq0: int) -> None:
        st = self._status
        if st is not None and self._status_seq > seq0 and st.state in (MachineState.HOLD, MachineState.DOOR):
            raise MotionHeld(f"motion held ({st.state.value}); resume or cancel explicitly")

    def _abandon_stream(self, stream: _Stream, exc: DeviceError) -> None:
        """The caller gave up on `stream` (and raises `exc`): nothing more of it is sent."""
        with self._cond:
            if not stream.finished:
                self._finish_stream_locked(stream, exc)
            self._consume_stream_error_locked(stream)

    def _consume_stream_error_locked(self, stream: _Stream) -> None:
        if self._stream_error is stream.error:
            self._stream_error = None  # the caller raises it; wait_idle must not raise it again

    def _finish_stream_locked(self, stream: _Stream, error: DeviceError | None) -> None:
        stream.finished = True
        stream.error = error
        with contextlib.suppress(ValueError):
            self._streams.remove(stream)
        if error is not None:
            # The moves queued after it start where it would have ended: they go too.
            for later in list(self._streams):
                later.finished, later.error = True, error
            self._streams.clear()
            self._planned_end = None
            if stream.epoch == self._epoch:
                self._stream_error = error  # an interruption is reported by the epoch instead
            log.error("gantry: stream of %s stopped: %s", stream.segments[0].command_id, error)
        self._cond.notify_all()

    def _fail_streams_locked(self, exc: DeviceError) -> None:
        for stream in self._streams:
            stream.finished, stream.error = True, exc
        self._streams.clear()
        self._in_flight_segments.clear()
        self._planned_end = None

    def _stream_failure_locked(self, stream: _Stream, now: float) -> DeviceError | None:
        if stream.epoch != self._epoch:
            return self._interruption or ControllerReset("gantry controller was interrupted")
        if not self._link_up:
            return DeviceNotConnected("gantry not connected")
        for seg in stream.segments[: stream.sent]:
            entry = cast(_Pending, seg.entry)
            if entry.done.is_set():
                if isinstance(entry.result, DeviceError):
                    return entry.result
                if isinstance(entry.result, grbl.ErrorLine):
                    return GrblCommandError(
                        entry.result.code, entry.result.text, command_id=entry.command_id, line=entry.line
                    )
            elif now > stream.deadline or self._ack_lost_locked(entry, now):
                try:
                    self._cond.release()  # _await takes the lock itself
                    self._await(entry, 0.0)
                except DeviceError as exc:
                    return exc
                finally:
                    self._cond.acquire()
        if now > stream.deadline:
            return DeviceTimeout(f"gantry move {stream.segments[0].command_id} not sent within its budget")
        return None

    def _ack_lost_locked(self, entry: _Pending, now: float) -> bool:
        """A segment's ``ok`` is lost when, well after it was sent, a report shows the RX buffer
        empty (the line was parsed) and the planner not full (so grbl was not holding the line
        back, as it does while its planner is full — in a feed hold, say): its ok came first."""
        timeout_s = self.config.command_timeout_s
        st = self._status
        return (
            st is not None
            and now - entry.sent_at > timeout_s
            and self._status_at > entry.sent_at + timeout_s / 2
            and st.rx_bytes_free is not None
            and st.rx_bytes_free >= self._rx_budget
            and st.planner_blocks_free is not None
            and st.planner_blocks_free > 0
        )

    def _window_allows_locked(self, seg: Segment) -> bool:
        """Whether sending `seg` keeps the travel queued ahead of the machine within bound."""
        segs = self._in_flight_segments
        st = self._status
        axes = self._controller_axes or self.config.axes
        position = None if st is None else st.position(axes)
        if st is not None and st.state == MachineState.IDLE:
            # Idle: every line answered before this report has run.
            while segs and segs[0].entry.done.is_set() and segs[0].entry.acked_status_seq < self._status_seq:
                segs.popleft()
        ahead = sum(s.length_mm for s in segs)
        if segs and position is not None:
            behind, ahead = queued_travel(segs, grbl.positions_to_tuple(position, axes))
            for _ in range(behind):
                segs.popleft()
        return not segs or ahead + seg.length_mm <= self.config.max_queued_travel_mm + 1e-9

    def _streamer_main(self) -> None:
        while not self._closing.is_set():
            try:
                self._stream_once()
            except Exception as exc:  # a bug here must not leave moves waiting on a dead thread
                log.exception("gantry streamer failed")
                with self._cond:
                    self._fail_streams_locked(DeviceError(f"gantry streamer failed: {exc}"))
                    self._stream_error = DeviceError(f"gantry streamer failed: {exc}")
                    self._cond.notify_all()
                self._closing.wait(0.1)  # no busy loop on a bug that repeats

    def _stream_once(self) -> None:
        """One step of the streamer: finish, fail, wait, or send the next segment."""
        with self._cond:
            stream = self._streams[0] if self._streams else None
            if stream is None:
                self._cond.wait(0.5)
                return
            now = time.monotonic()
            failure = self._stream_failure_locked(stream, now)
            if stream.finished:
                return
            if failure is not None:
                self._finish_stream_locked(stream, failure)
                return
            wait_s = max(0.0, min(0.5, stream.deadline - now))
            if stream.sent == len(stream.segments):
                if all(cast(_Pending, s.entry).done.is_set() for s in stream.segments):
                    self._finish_stream_locked(stream, None)
                else:
                    self._cond.wait(wait_s)
                return
            seg = stream.segments[stream.sent]
            if not self._window_allows_locked(seg):
                self._cond.wait(wait_s)
                return
        try:
            entry = self._submit(seg.line, command_id=seg.command_id, deadline=stream.deadline)
        except (DeviceError, BadInput) as exc:
            error = exc if isinstance(exc, DeviceError) else DeviceError(exc.message)
            with self._cond:
                if not stream.finished:
                    self._finish_stream_locked(stream, error)
            return
        with self._cond:
            seg.entry = entry
            stream.sent += 1
            if entry.epoch == self._epoch and not stream.finished:
                self._in_flight_segments.append(seg)
            self._cond.notify_all()

    # ---- sending ---------------------------------------------------------------------------

    def _next_id(self) -> str:
        return f"{self.config.command_id_prefix}-{next(self._ids):06d}"

    def _submit(self, line: str, *, command_id: str | None = None, deadline: float | None = None) -> _Pending:
        """Queue one line within the RX budget (character counting) and write it."""
        if len(line) > self.config.max_line_chars:
            raise BadInput(f"line longer than {self.config.max_line_chars} characters: {line!r}")
        data = (line + "\n").encode("ascii")
        entry = _Pending(command_id or self._next_id(), line, len(data))
        deadline = deadline or time.monotonic() + self.config.command_timeout_s
        with self._send_lock:
            with self._cond:
                if not self._link_up:
                    raise DeviceNotConnected("gantry not connected")
                if self._needs_resync:
                    self._resync_locked(deadline)
                epoch0 = self._epoch
                while self._in_flight_bytes + entry.nbytes > self._rx_budget:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise DeviceTimeout(f"RX buffer did not free up for command {entry.command_id}")
                    self._cond.wait(remaining)
                    if self._epoch != epoch0 or not self._link_up:
                        raise self._interruption or DeviceNotConnected("gantry link lost")
                entry.epoch = self._epoch
                self._last_submit_epoch = self._epoch
                self._pending.append(entry)
                self._in_flight_bytes += entry.nbytes
            entry.sent_at = time.monotonic()
            try:
                self._write(data)
            except DeviceError as exc:
                with self._cond:
                    if entry in self._pending:
                        self._pending.remove(entry)
                        self._in_flight_bytes -= entry.nbytes
                entry.finish(exc, time.monotonic())
                raise
        log.debug("gantry command %s sent: %s", entry.command_id, line)
        return entry

    def _await(self, entry: _Pending, timeout_s: float) -> CommandAck:
        if not entry.done.wait(timeout_s):
            with self._cond:
                if not entry.done.is_set():
                    # The ok may be lost or merely late. Never resend (the line may have run):
                    # abandon what is in flight and re-synchronise before the next line.
                    for pending in self._pending:
                        pending.abandoned = True
                    self._needs_resync = True
            if not entry.done.is_set():
                self._emit_event(
                    "ack_timeout", f"no ok for {entry.line!r} within {timeout_s:.2f}s", entry.command_id
                )
                raise DeviceTimeout(
                    f"no acknowledgement for gantry command {entry.command_id} ({entry.line!r}) "
                    f"within {timeout_s:.2f}s; not resent"
                )
        result = entry.result
        if isinstance(result, DeviceError):
            raise result
        if isinstance(result, grbl.ErrorLine):
            raise GrblCommandError(result.code, result.text, command_id=entry.command_id, line=entry.line)
        return CommandAck(entry.command_id, entry.line, entry.sent_at, entry.acked_at)

    def _resync_locked(self, deadline: float) -> None:
        """After a lost ok: wait for a status report showing the controller's RX buffer empty.

        Every line sent before then has been parsed and its ``ok``, if any, printed before that
        report, so entries still waiting are lost acks and can be dropped without guessing.
        """
        seq0 = self._status_seq
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeout("gantry stream could not be re-synchronised after a lost ok")
            self._cond.wait(remaining)
            if not self._link_up:
                raise DeviceNotConnected("gantry link lost")
            st = self._status
            if self._status_seq == seq0 or st is None:
                continue
            seq0 = self._status_seq
            # Without Bf in the report, a fresh Idle means nothing is left to parse.
            empty = (
                st.rx_bytes_free >= self._rx_budget
                if st.rx_bytes_free is not None
                else st.state == MachineState.IDLE
            )
            if not empty:
                continue
            lost = [e for e in self._pending if e.abandoned]
            for e in lost:
                self._pending.remove(e)
                self._in_flight_bytes -= e.nbytes
                e.finish(DeviceTimeout(f"ack for {e.command_id} lost"), time.monotonic())
            self._needs_resync = False
            if lost:
                log.warning(
                    "gantry: %d lost ack(s) (%s); stream re-synchronised",
                    len(lost),
                    ", ".join(e.command_id for e in lost),
                )
            return

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            ser = self._serial
            if ser is None or not self._link_up:
                raise DeviceNotConnected("gantry not connected")
            try:
                ser.write(data)
            except (serial.SerialException, OSError, termios.error, TypeError, AttributeError) as exc:
                # TypeError / AttributeError: pyserial's fd vanished under a concurrent close.
                raise DeviceNotConnected(f"gantry write failed: {exc}") from exc

    def _wait_fresh_status(self, timeout_s: float) -> grbl.StatusReport:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seq0 = self._status_seq
            while self._status_seq == seq0 or self._status is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout("no gantry status report")
                self._cond.wait(remaining)
            return self._status

    # ---- reader side -----------------------------------------------------------------------

    def _fail_pending_locked(self, exc: DeviceError) -> None:
        now = time.monotonic()
        for entry in self._pending:
            entry.finish(exc, now)
        self._pending.clear()
        self._in_flight_bytes = 0
        self._needs_resync = False

    def _interrupt_locked(self, exc: DeviceError) -> None:
        self._homed = False
        self._interruption = exc
        self._epoch += 1
        self._fail_pending_locked(exc)
        self._fail_streams_locked(exc)
        self._cond.notify_all()

    def _dispatch(self, text: str) -> None:
        if not text:
            return
        parsed = grbl.parse_line(text)
        now = time.monotonic()
        event: tuple[str, str] | None = None
        with self._cond:
            if isinstance(parsed, grbl.StatusReport):
                self._status = parsed
                self._status_at = now
                self._status_seq += 1
            elif isinstance(parsed, (grbl.Ok, grbl.ErrorLine)):
                if self._pending:
                    entry = self._pending.popleft()
                    self._in_flight_bytes -= entry.nbytes
                    entry.acked_status_seq = self._last_ack_status_seq = self._status_seq
                    if entry.abandoned:
                        log.warning("gantry: late %s for abandoned command %s", text, entry.command_id)
                    entry.finish(parsed, now)
                else:
                    log.warning("gantry: %r with nothing in flight (an ack given up as lost)", text)
            elif isinstance(parsed, grbl.AlarmLine):
                self._alarm = parsed.code
                log.error("gantry ALARM:%d %s", parsed.code, parsed.text)
                self._interrupt_locked(GrblAlarm(parsed.code, parsed.text))
                event = ("alarm", f"ALARM:{parsed.code} {parsed.text}")
            elif isinstance(parsed, grbl.Banner):
                expected = self._expect_banner
                self._expect_banner = False
                # The reset cleared the alarm latch; the controller now sits in its homing lock.
                self._alarm = None
                reason = "soft reset" if expected else "unexpected controller reset"
                if not expected:
                    log.error("gantry: %s (%s); in-flight commands failed, homing lost", reason, text)
                self._interrupt_locked(ControllerReset(f"gantry controller restarted ({reason})"))
                event = ("reset", reason)
            else:
                if self._pending:
                    self._pending[0].responses.append(parsed)
                if isinstance(parsed, grbl.MessageLine):
                    log.info("gantry says: %s", parsed.text)
                else:
                    log.debug("gantry: %s", text)
            self._cond.notify_all()
        if event is not None:
            self._emit_event(*event)

    def _reader_main(self) -> None:
        while not self._closing.is_set():
            ser = self._serial
            try:
                if ser is None:
                    raise serial.SerialException("port closed")
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError, termios.error, TypeError, AttributeError) as exc:
                # TypeError / AttributeError: pyserial's fd vanished under a concurrent close().
                if self._closing.is_set():
                    break
                self._on_link_lost(exc)
                if not self._reconnect():
                    break
                continue
            self._rx_buf += data
            while True:
                end = self._rx_buf.find(b"\n")
                if end < 0:
                    break
                raw = bytes(self._rx_buf[:end])
                del self._rx_buf[: end + 1]
                self._dispatch(raw.decode("ascii", "replace").strip())

    def _poller_main(self) -> None:
        period = 1.0 / self.config.status_poll_hz
        while not self._closing.wait(period):
            if self._link_up:
                # On failure the reader notices the loss and reconnects.
                with contextlib.suppress(DeviceNotConnected):
                    self._write(grbl.STATUS_QUERY)

    def _on_link_lost(self, exc: BaseException) -> None:
        log.error("gantry serial link lost: %s", exc)
        with self._cond:
            self._link_up = False
            ser, self._serial = self._serial, None
            self._interrupt_locked(DeviceNotConnected(f"gantry serial link lost: {exc}"))
        if ser is not None:
            with self._write_lock:  # not while the poller or a sender is mid-write
                _close_quietly(ser)
        self._emit_event("disconnected", str(exc))

    def _reconnect(self) -> bool:
        """Reopen the port with capped exponential backoff until it answers, `close()` is
        called, or `reconnect_attempts` (when set) ran out. `reconnect_attempt` says how far it
        got (the service's readiness shows it)."""
        delay = self.config.reconnect_backoff_initial_s
        limit = self.config.reconnect_attempts
        for attempt in itertools.count(1) if limit is None else range(1, limit + 1):
            self.reconnect_attempt = attempt
            if self._closing.wait(delay):
                return False
            delay = min(delay * 2, self.config.reconnect_backoff_max_s)
            try:
                ser = self._open()
            except DeviceNotConnected as exc:
                # Quiet after the first few: a cable left out for an hour must not flood the log.
                log.log(logging.INFO if attempt <= 8 else logging.DEBUG, "gantry reconnect attempt %d failed: %s", attempt, exc)
                continue
            try:
                self._handshake(ser)
            except (DeviceError, serial.SerialException, OSError, termios.error) as exc:
                log.warning("gantry reconnect attempt %d: handshake failed: %s", attempt, exc)
                _close_quietly(ser)
                continue
            if self._closing.is_set():
                _close_quietly(ser)
                return False
            with self._cond:
                self._serial = ser
                self._homed = False
                self._link_up = True
                self._cond.notify_all()
            self.reconnect_attempt = 0
            log.warning("gantry reconnected after %d attempt(s); homing required", attempt)
            self._emit_event("reconnected", f"after {attempt} attempt(s); unhomed")
            return True
        log.error("gantry: gave up reconnecting after %s attempts", limit)
        self._emit_event("gave_up", f"no connection after {limit} attempts")
        return False

    # ---- handshake (runs before the reader, or on the reader thread while reconnecting) ----

    def _open(self) -> serial.Serial:
        try:
            return self._serial_factory(self.config)
        except (serial.SerialException, OSError, termios.error, ValueError) as exc:
            raise DeviceNotConnected(f"cannot open gantry port {self.config.port}: {exc}") from exc

    def _read_line(self, ser: serial.Serial, deadline: float) -> str | None:
        while True:
            end = self._rx_buf.find(b"\n")
            if end >= 0:
                raw = bytes(self._rx_buf[:end])
                del self._rx_buf[: end + 1]
                return raw.decode("ascii", "replace").strip()
            if time.monotonic() >= deadline:
                return None
            self._rx_buf += ser.read(ser.in_waiting or 1)

    def _wait_banner(self, ser: serial.Serial, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while (text := self._read_line(ser, deadline)) is not None:
            if isinstance(grbl.parse_line(text), grbl.Banner):
                return True
        return False

    def _exchange(self, ser: serial.Serial, line: str) -> list[grbl.GrblLine]:
        """Send-response during the handshake: write, collect lines up to ``ok``."""
        command_id = self._next_id()
        log.debug("gantry handshake command %s: %s", command_id, line)
        ser.write((line + "\n").encode("ascii"))
        deadline = time.monotonic() + self.config.command_timeout_s
        lines: list[grbl.GrblLine] = []
        while (text := self._read_line(ser, deadline)) is not None:
            parsed = grbl.parse_line(text)
            if isinstance(parsed, grbl.Ok):
                return lines
            if isinstance(parsed, grbl.ErrorLine):
                raise GrblCommandError(parsed.code, parsed.text, command_id=command_id, line=line)
            if isinstance(parsed, (grbl.Banner, grbl.AlarmLine)):
                raise DeviceError(f"gantry restarted during handshake ({text})")
            if not isinstance(parsed, grbl.StatusReport):
                lines.append(parsed)
        raise DeviceTimeout(f"no answer to {line!r} during handshake (command {command_id})")

    def _handshake(self, ser: serial.Serial) -> None:
        self._rx_buf.clear()
        if not self._wait_banner(ser, self.config.banner_wait_s):
            # Boards that do not reset on port open stay silent: provoke a banner.
            ser.write(grbl.SOFT_RESET)
            if not self._wait_banner(ser, self.config.reset_banner_timeout_s):
                raise DeviceNotConnected(f"no grbl banner on {self.config.port}")
        info = self._exchange(ser, "$I")
        settings = self._exchange(ser, "$$")
        rx_budget, blocks, axes = self.config.rx_buffer_fallback_bytes, None, ""
        for item in info:
            if isinstance(item, grbl.OptionsLine):
                blocks = item.planner_blocks
                if item.rx_buffer_bytes:
                    # grbl's ring buffer holds one character less than its size.
                    rx_budget = item.rx_buffer_bytes - 1
            elif isinstance(item, grbl.AxesLine):
                axes = item.letters
        if not axes:
            axes = "XYZ"  # classic Grbl reports no [AXS:…] and has three axes
        missing = [a for a in self.config.axes if a not in axes]
        if missing:
            log.warning("gantry controller lacks axes %s (has %s)", "".join(missing), axes)
        self._check_travel({s.number: s.value for s in settings if isinstance(s, grbl.SettingLine)}, axes)
        ser.write(grbl.STATUS_QUERY)
        deadline = time.monotonic() + self.config.command_timeout_s
        report: grbl.StatusReport | None = None
        while report is None and (text := self._read_line(ser, deadline)) is not None:
            parsed = grbl.parse_line(text)
            if isinstance(parsed, grbl.StatusReport):
                report = parsed
        if report is None:
            raise DeviceTimeout("no status report during handshake")
        with self._cond:
            self._rx_budget = rx_budget
            self._planner_blocks = blocks
            self._controller_axes = axes
            self._settings = {s.number: s.value for s in settings if isinstance(s, grbl.SettingLine)}
            self._status = report
            self._status_at = time.monotonic()
            self._status_seq += 1
            self._homed = False
            self._alarm = None
            self._pending.clear()
            self._in_flight_bytes = 0
            self._needs_resync = False
            self._in_flight_segments.clear()
            self._planned_end = None
        log.info(
            "gantry handshake on %s: axes %s, rx buffer %d bytes, planner %s blocks, state %s",
            self.config.port,
            axes,
            rx_budget + 1,
            blocks,
            report.state.value,
        )

    def _check_travel(self, settings: Mapping[int, str], axes: str) -> None:
        """Warn when our limits span more than the controller's max travel ($130+i): the two
        configurations disagree and the controller would alarm on targets we allow."""
        for i, axis in enumerate(axes):
            if axis not in "XYZU":
                continue
            try:
                travel = float(settings[130 + i])
                span = self.config.limits.range_for(axis)
            except (KeyError, ValueError, BadInput):
                continue
            if span.max - span.min > travel + 1e-6:
                log.warning(
                    "gantry limits for %s span %.1f mm but the controller's max travel is %.1f mm",
                    axis,
                    span.max - span.min,
                    travel,
                )

    def _emit_event(self, kind: str, detail: str, command_id: str | None = None) -> None:
        self._emit(GantryEvent(kind, detail, command_id, time.monotonic()))


def _axes_of(target: MachinePose | Mapping[str, float]) -> dict[str, float]:
    if isinstance(target, MachinePose):
        return target.axes()
    axes = {str(k).upper(): float(v) for k, v in target.items()}
    return axes


def _open_serial(config: GrblConfig) -> serial.Serial:
    return serial.Serial(config.port, config.baudrate, timeout=0.1, write_timeout=1.0, exclusive=True)


def _close_quietly(ser: serial.Serial) -> None:
    # Best effort on a port that may already be gone.
    with contextlib.suppress(Exception):
        ser.cancel_read()
    with contextlib.suppress(Exception):
        ser.close()
