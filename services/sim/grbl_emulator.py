"""A grblHAL controller emulator for the 7-axis gantry (X Y Z A B C U), served on a real pty.

It speaks the bytes of GRBL 1.1 / grblHAL: banner on start and on soft reset, ``ok`` /
``error:N`` per line, ``?`` status reports, the homing lock, soft and hard limits, feed hold,
resume, jog cancel, an RX buffer of fixed size whose overruns are recorded, and motion that takes
the time the feed rate implies. All state lives on one thread; test hooks run on that thread.

Simplifications (documented, deliberate): no acceleration (a block moves at constant speed and a
feed hold stops at once, ``Hold:0``); mm only (G20 → error:20); no work offsets (WPos = MPos);
a ``\\r`` is ignored rather than ending a line.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Self

from services.sim.pty_link import PtyEmulator
from shared.protocols import grbl
from shared.protocols.grbl import MachineState

__all__ = ["GrblEmulatorConfig", "GrblEmulatorStats", "GrblEmulator"]

log = logging.getLogger(__name__)

_DEFAULT_TRAVEL: dict[str, tuple[float, float]] = {
    "X": (0.0, 3000.0),
    "Y": (0.0, 1500.0),
    "Z": (0.0, 500.0),
    "A": (-180.0, 180.0),
    "B": (-90.0, 90.0),
    "C": (-180.0, 180.0),
    "U": (0.0, 30.0),
}
# Z homes up (clear of the plants), the needle homes retracted.
_DEFAULT_HOME: dict[str, float] = {"X": 0.0, "Y": 0.0, "Z": 500.0, "A": 0.0, "B": 0.0, "C": 0.0, "U": 0.0}
_UNLOCK_MSG = "'$H'|'$X' to unlock"
_WORD_RE = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


@dataclass
class GrblEmulatorConfig:
    axes: str = grbl.AXES
    travel: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(_DEFAULT_TRAVEL))
    home_position: dict[str, float] = field(default_factory=lambda: dict(_DEFAULT_HOME))
    max_rate_mm_per_min: float = 30000.0
    rx_buffer_bytes: int = 1024
    planner_blocks: int = 35
    max_line_chars: int = 80
    homing_duration_s: float = 0.2
    soft_limits: bool = True
    homing_required: bool = True
    firmware: str = "GrblHAL"
    version: str = "1.1f"
    banner_help: str = "'$' or '$HELP' for help"
    name: str = "grbl"
    keep_records: int = 100_000  # lines / codes / real-time timestamps kept for snapshot_stats


@dataclass
class GrblEmulatorStats:
    """What a test can check afterwards (a snapshot, taken on the emulator thread)."""

    lines: list[str]
    oks_sent: int
    errors_sent: list[int]
    alarms_sent: list[int]
    max_rx_bytes: int
    rx_overruns: int
    realtime_at: dict[int, list[float]]
    resets: int


@dataclass
class _Block:
    target: list[float]
    duration_s: float
    feed_mm_per_min: float
    jog: bool
    start_pos: list[float] = field(default_factory=list)
    started_at: float | None = None


class GrblEmulator(PtyEmulator):
    """grblHAL on a pty: `start()`, point a driver at `port`, `stop()`."""

    def __init__(self, config: GrblEmulatorConfig | None = None) -> None:
        self.config = config or GrblEmulatorConfig()
        cfg = self.config
        self._axes = cfg.axes
        self._n = len(cfg.axes)
        super().__init__(cfg.name, calls_name="grbl")
        # RX buffer: complete lines waiting for the parser, plus the line being received. Grbl's
        # ring buffer keeps one slot free, so it holds rx_buffer_bytes - 1 characters.
        self._rx_capacity = cfg.rx_buffer_bytes - 1
        self._rx_lines: deque[tuple[bytes, bool]] = deque()
        self._rx_partial = bytearray()
        self._rx_partial_damaged = False
        self._rx_count = 0
        self._planner: deque[_Block] = deque()
        self._current: _Block | None = None
        self._settings = self._default_settings()
        # Bounded, so a long-running digital twin does not grow without end.
        self._stats_lines: deque[str] = deque(maxlen=cfg.keep_records)
        self._oks_sent = 0
        self._errors_sent: deque[int] = deque(maxlen=cfg.keep_records)
        self._alarms_sent: deque[int] = deque(maxlen=cfg.keep_records)
        self._max_rx = 0
        self._overruns = 0
        self._realtime_at: dict[int, deque[float]] = {}
        self._resets = 0
        self._drop_oks = 0
        self._status_muted = False
        self._heading_listeners: list[Callable[[dict[str, float], bool], None]] = []
        self._power_on(first=True)

    def start(self) -> Self:
        if self._thread is None:
            super().start()
            self._call(self._send_banner)
        return self

    def on_heading(self, listener: Callable[[dict[str, float], bool], None]) -> None:
        """Call `listener(target, homing)` for each move the planner accepts (its end position, by
        axis letter) and each homing cycle started (the home position): on the emulator's thread,
        so it must return at once (the sim's camera reads ahead the view there)."""
        self._call(lambda: self._heading_listeners.append(listener))

    def _tell_heading(self, target: list[float], *, homing: bool) -> None:
        axes = dict(zip(self._axes, target, strict=True))
        for listener in self._heading_listeners:
            try:
                listener(axes, homing)
            except Exception:  # a listener's bug must not stop the controller
                log.exception("grbl emulator: heading listener failed")

    # ---- test hooks (each runs on the emulator thread) -------------------------------------

    def drop_next_ok(self, count: int = 1) -> None:
        """Execute the next `count` lines but swallow their ``ok`` (a lost acknowledgement)."""

        def hook() -> None:
            self._drop_oks += count

        self._call(hook)

    def inject_alarm(self, code: int = 1) -> None:
        """Trip an alarm as a limit switch would (default ALARM:1, hard limit)."""
        self._call(lambda: self._critical_alarm(code, time.monotonic()))

    def power_cycle(self) -> None:
        """The board restarts by itself (brown-out, reset button): banner mid-session, unhomed."""

        def hook() -> None:
            self._freeze(time.monotonic())
            self._power_on(first=False)
            self._send_banner()

        self._call(hook)

    def push(self, line: str) -> None:
        """Print an arbitrary line now, as the controller's own pushes (``[MSG:…]``) appear."""
        self._call(lambda: self._send(line))

    def mute_status(self, muted: bool = True) -> None:
        """Stop answering ``?`` (a controller whose main loop hung)."""

        def hook() -> None:
            self._status_muted = muted

        self._call(hook)

    def unplug(self) -> None:
        """Pull the cable: the pty disappears and the client's port fails."""
        self._call(self._link.unplug)

    def replug(self) -> None:
        """Plug back in: a new pty behind the same `port`; the board powers up (unhomed)."""

        def hook() -> None:
            self._link.plug()
            self._power_on(first=False)
            self._send_banner()

        self._call(hook)

    def snapshot_stats(self) -> GrblEmulatorStats:
        return self._call(
            lambda: GrblEmulatorStats(
                lines=list(self._stats_lines),
                oks_sent=self._oks_sent,
                errors_sent=list(self._errors_sent),
                alarms_sent=list(self._alarms_sent),
                max_rx_bytes=self._max_rx,
                rx_overruns=self._overruns,
                realtime_at={k: list(v) for k, v in self._realtime_at.items()},
                resets=self._resets,
            )
        )

    @property
    def state(self) -> MachineState:
        return self._call(lambda: self._state)

    @property
    def homed(self) -> bool:
        return self._call(lambda: self._homed)

    def position(self) -> dict[str, float]:
        """Machine position now, by axis letter (mm / degrees)."""
        return self._call(lambda: dict(zip(self._axes, self._position(time.monotonic()), strict=True)))

    # ---- thread ----------------------------------------------------------------------------

    def _turn(self) -> None:
        now = time.monotonic()
        self._advance(now)
        data = self._link.read()
        if data:
            self._receive(data, now)
        self._advance(now)
        self._process_lines(now)

    def _wait_s(self, now: float) -> float:
        deadline = now + 0.05
        if self._current is not None and self._current.started_at is not None:
            deadline = min(deadline, self._current.started_at + self._current.duration_s)
        if self._homing_until is not None:
            deadline = min(deadline, self._homing_until)
        if self._dwell_until is not None:
            deadline = min(deadline, self._dwell_until)
        return max(0.0, deadline - now)

    # ---- output ----------------------------------------------------------------------------

    def _send(self, line: str) -> None:
        self._link.write(line.encode("ascii", "replace") + b"\r\n")

    def _ok(self) -> None:
        if self._drop_oks > 0:
            self._drop_oks -= 1
            log.info("emulator: dropping an ok (test hook)")
            return
        self._oks_sent += 1
        self._send("ok")

    def _error(self, code: int) -> None:
        self._errors_sent.append(code)
        self._send(grbl.ErrorLine(code).to_line())

    def _send_banner(self) -> None:
        cfg = self.config
        self._send(grbl.Banner(cfg.firmware, cfg.version, cfg.banner_help).to_line())
        if self._state == MachineState.ALARM:
            self._send(grbl.MessageLine(_UNLOCK_MSG).to_line())

    # ---- state -----------------------------------------------------------------------------

    def _power_on(self, *, first: bool) -> None:
        if first:
            self._pos = [self.config.home_position.get(a, 0.0) for a in self._axes]
        self._homed = False
        self._state = MachineState.ALARM if self.config.homing_required else MachineState.IDLE
        self._await_reset = False
        self._reset_buffers()

    def _reset_buffers(self) -> None:
        self._rx_lines.clear()
        self._rx_partial.clear()
        self._rx_partial_damaged = False
        self._rx_count = 0
        self._planner.clear()
        self._current = None
        self._holding = False
        self._homing_until: float | None = None
        self._dwell_until: float | None = None
        self._dwell_s: float | None = None
        self._absolute = True
        self._motion_mode = 0
        self._feed_mm_per_min = 0.0
        self._drop_oks = 0

    def _position(self, now: float) -> list[float]:
        cur = self._current
        if cur is None or cur.started_at is None or cur.duration_s <= 0:
            return list(self._pos)
        frac = min(1.0, max(0.0, (now - cur.started_at) / cur.duration_s))
        return [s + (t - s) * frac for s, t in zip(cur.start_pos, cur.target, strict=True)]

    def _start_block(self, block: _Block, at: float) -> None:
        block.start_pos = list(self._pos)
        block.started_at = at
        self._current = block
        self._state = MachineState.JOG if block.jog else MachineState.RUN

    def _advance(self, now: float) -> None:
        if self._homing_until is not None and now >= self._homing_until:
            self._homing_until = None
            self._pos = [self.config.home_position.get(a, 0.0) for a in self._axes]
            self._homed = True
            self._state = MachineState.IDLE
            self._ok()
        while self._current is not None:
            cur = self._current
            if cur.started_at is None:
                break
            end = cur.started_at + cur.duration_s
            if now < end:
                break
            self._pos = list(cur.target)
            self._current = None
            if self._planner:
                # Chain at the block's end time, not `now`, so timing does not drift.
                self._start_block(self._planner.popleft(), end)
            elif self._state in (MachineState.RUN, MachineState.JOG):
                self._state = MachineState.IDLE
        if (
            self._dwell_s is not None
            and self._dwell_until is None
            and self._current is None
            and not self._planner
        ):
            # G4 waits for the planner to drain, then dwells; grbl reports Idle meanwhile.
            self._dwell_until = now + self._dwell_s
        if self._dwell_until is not None and now >= self._dwell_until:
            self._dwell_until = None
            self._dwell_s = None
            self._ok()

    # ---- input -----------------------------------------------------------------------------

    def _receive(self, data: bytes, now: float) -> None:
        for byte in data:
            if grbl.is_realtime_byte(byte):
                self._realtime_at.setdefault(byte, deque(maxlen=self.config.keep_records)).append(now)
                self._realtime(byte, now)
                continue
            if byte == 0x0D:
                continue
            if self._rx_count >= self._rx_capacity:
                # What a UART does when its buffer is full: the character is lost. The damaged
                # line is answered with error:11 when its end arrives.
                self._overruns += 1
                self._rx_partial_damaged = True
                continue
            self._rx_count += 1
            self._max_rx = max(self._max_rx, self._rx_count)
            if byte == 0x0A:
                self._rx_lines.append((bytes(self._rx_partial), self._rx_partial_damaged))
                self._rx_partial.clear()
                self._rx_partial_damaged = False
            else:
                self._rx_partial.append(byte)

    def _realtime(self, byte: int, now: float) -> None:
        self._advance(now)
        if byte == grbl.STATUS_QUERY[0]:
            if not self._status_muted:
                self._send(self._status_line(now))
        elif byte == grbl.FEED_HOLD[0]:
            self._feed_hold(now)
        elif byte == grbl.CYCLE_START[0]:
            self._cycle_start(now)
        elif byte == grbl.SOFT_RESET[0]:
            self._soft_reset(now)
        elif byte == grbl.JOG_CANCEL[0] and self._state == MachineState.JOG:
            self._cancel_jog(now)

    def _status_line(self, now: float) -> str:
        state = self._state
        substate = None
        if state == MachineState.HOLD:
            substate = 0
        feed = self._current.feed_mm_per_min if self._current is not None and not self._holding else 0.0
        report = grbl.StatusReport(
            state=state,
            substate=substate,
            mpos=tuple(self._position(now)),
            planner_blocks_free=self.config.planner_blocks - len(self._planner) - (self._current is not None),
            rx_bytes_free=self._rx_capacity - self._rx_count,
            feed_mm_per_min=feed,
            spindle_rpm=0.0,
        )
        return report.to_line()

    def _freeze(self, now: float) -> None:
        """Stop the current block where it is now, keeping the rest of it for a resume."""
        cur = self._current
        if cur is None or cur.started_at is None:
            return
        elapsed = now - cur.started_at
        self._pos = self._position(now)
        cur.duration_s = max(0.0, cur.duration_s - elapsed)
        cur.started_at = None

    def _feed_hold(self, now: float) -> None:
        if self._state == MachineState.JOG:
            # GRBL 1.1: a feed hold during a jog cancels the jog.
            self._cancel_jog(now)
        elif self._state in (MachineState.RUN, MachineState.IDLE):
            self._freeze(now)
            self._holding = True
            self._state = MachineState.HOLD

    def _cycle_start(self, now: float) -> None:
        if self._state != MachineState.HOLD:
            return
        self._holding = False
        cur = self._current
        if cur is not None:
            cur.start_pos = list(self._pos)
            cur.started_at = now
            self._state = MachineState.RUN
        elif self._planner:
            self._start_block(self._planner.popleft(), now)
        else:
            self._state = MachineState.IDLE

    def _cancel_jog(self, now: float) -> None:
        self._freeze(now)
        self._current = None
        self._planner = deque(b for b in self._planner if not b.jog)
        self._state = MachineState.IDLE

    def _soft_reset(self, now: float) -> None:
        self._resets += 1
        alarm = None
        if self._state == MachineState.HOME:
            alarm = 6
        elif self._state in (MachineState.RUN, MachineState.JOG) or (
            self._state == MachineState.HOLD
            and self._current is not None
            and self._current.started_at is not None
        ):
            alarm = 3
        self._freeze(now)
        was_alarm = self._state == MachineState.ALARM
        self._reset_buffers()
        self._await_reset = False
        if alarm is not None:
            self._alarms_sent.append(alarm)
            self._send(grbl.AlarmLine(alarm).to_line())
            self._homed = False
        if alarm is not None or was_alarm or (self.config.homing_required and not self._homed):
            self._state = MachineState.ALARM
        else:
            self._state = MachineState.IDLE
        self._send_banner()

    def _critical_alarm(self, code: int, now: float) -> None:
        """Hard / soft limit: stop at once, flush, and ignore lines until a soft reset."""
        self._freeze(now)
        self._reset_buffers()
        if code != 2:
            # A hard stop loses steps; a soft-limit refusal happens before motion and keeps them.
            self._homed = False
        self._state = MachineState.ALARM
        self._await_reset = True
        self._alarms_sent.append(code)
        self._send(grbl.AlarmLine(code).to_line())
        self._send(grbl.MessageLine("Reset to continue").to_line())

    # ---- line parser -----------------------------------------------------------------------

    def _parser_busy(self) -> bool:
        return (
            self._await_reset
            or self._homing_until is not None
            or self._dwell_s is not None
            or len(self._planner) + (self._current is not None) >= self.config.planner_blocks
        )

    def _process_lines(self, now: float) -> None:
        while self._rx_lines and not self._parser_busy():
            raw, damaged = self._rx_lines.popleft()
            self._rx_count -= len(raw) + 1
            text = raw.decode("ascii", "replace")
            self._stats_lines.append(text)
            if damaged or len(text) > self.config.max_line_chars:
                self._error(11)
                continue
            self._execute(text, now)

    def _execute(self, text: str, now: float) -> None:
        line = re.sub(r"\(.*?\)|;.*$", "", text).replace(" ", "").replace("\t", "").upper()
        if not line:
            self._ok()
            return
        if line.startswith("$"):
            self._system(line, now)
            return
        if self._state in (MachineState.ALARM, MachineState.JOG):
            self._error(9)
            return
        self._gcode(line, now)

    def _system(self, line: str, now: float) -> None:
        state = self._state
        idle_or_alarm = state in (MachineState.IDLE, MachineState.ALARM)
        if line == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            self._ok()
        elif line == "$$":
            if not idle_or_alarm:
                self._error(8)
                return
            for number in sorted(self._settings):
                self._send(grbl.SettingLine(number, self._settings[number]).to_line())
            self._ok()
        elif line == "$I":
            cfg = self.config
            self._send(f"[VER:{cfg.version}.20240101:LeafGrasp emulator]")
            self._send(
                grbl.OptionsLine("VNMHSL", cfg.planner_blocks, cfg.rx_buffer_bytes, (str(self._n),)).to_line()
            )
            self._send(grbl.AxesLine(self._n, self._axes).to_line())
            self._send("[FIRMWARE:grblHAL]")
            self._ok()
        elif line == "$G":
            distance = "G90" if self._absolute else "G91"
            feed = grbl.format_number(self._feed_mm_per_min, 0)
            self._send(f"[GC:G{self._motion_mode} G54 G17 G21 {distance} G94 M5 M9 T0 F{feed} S0]")
            self._ok()
        elif line == "$H":
            if not idle_or_alarm:
                self._error(8)
                return
            self._state = MachineState.HOME
            self._homing_until = now + self.config.homing_duration_s
            self._tell_heading([self.config.home_position.get(a, 0.0) for a in self._axes], homing=True)
        elif line == "$X":
            if state == MachineState.ALARM:
                self._state = MachineState.IDLE
                self._send(grbl.MessageLine("Caution: Unlocked").to_line())
            self._ok()
        elif line.startswith("$J="):
            if state not in (MachineState.IDLE, MachineState.JOG):
                self._error(8)
                return
            self._jog(line[3:], now)
        elif re.fullmatch(r"\$\d+=.*", line):
            number_text, _, value = line[1:].partition("=")
            number = int(number_text)
            if number not in self._settings:
                self._error(3)
                return
            if not idle_or_alarm:
                self._error(8)
                return
            self._settings[number] = value
            self._ok()
        else:
            self._error(3)

    def _words(self, line: str) -> list[tuple[str, float]] | int:
        """The line's words, or the GRBL error code for a malformed line."""
        words: list[tuple[str, float]] = []
        pos = 0
        for match in _WORD_RE.finditer(line):
            if match.start() != pos:
                return 1 if not line[pos].isalpha() else 2
            words.append((match.group(1), float(match.group(2))))
            pos = match.end()
        if pos != len(line):
            return 1 if not line[pos].isalpha() else 2
        return words

    def _target(self, axis_words: Mapping[str, float], absolute: bool) -> list[float]:
        base = list(self._planned_end())
        for i, axis in enumerate(self._axes):
            if axis in axis_words:
                base[i] = axis_words[axis] if absolute else base[i] + axis_words[axis]
        return base

    def _planned_end(self) -> list[float]:
        if self._planner:
            return list(self._planner[-1].target)
        if self._current is not None:
            return list(self._current.target)
        return list(self._pos)

    def _beyond_travel(self, target: list[float]) -> bool:
        for axis, value in zip(self._axes, target, strict=True):
            low, high = self.config.travel.get(axis, (-math.inf, math.inf))
            if value < low - 1e-6 or value > high + 1e-6:
                return True
        return False

    def _duration_s(self, start: list[float], target: list[float], feed_mm_per_min: float) -> float:
        deltas = [abs(t - s) for s, t in zip(start, target, strict=True)]
        distance = math.sqrt(sum(d * d for d in deltas))
        if distance == 0:
            return 0.0
        rate = min(feed_mm_per_min, self.config.max_rate_mm_per_min)
        return distance / (rate / 60.0)

    def _plan(self, target: list[float], feed_mm_per_min: float, *, jog: bool, now: float) -> None:
        start = self._planned_end()
        block = _Block(target, self._duration_s(start, target, feed_mm_per_min), feed_mm_per_min, jog)
        if self._current is None and not self._planner and not self._holding:
            self._start_block(block, now)
        else:
            self._planner.append(block)
        self._tell_heading(target, homing=False)

    def _gcode(self, line: str, now: float) -> None:
        words = self._words(line)
        if isinstance(words, int):
            self._error(words)
            return
        axis_words: dict[str, float] = {}
        motion: int | None = None
        dwell = False
        absolute = self._absolute
        feed = self._feed_mm_per_min
        p_value: float | None = None
        for letter, value in words:
            if letter == "G":
                code = round(value, 1)
                if code in (0, 1):
                    if motion is not None:
                        self._error(21)
                        return
                    motion = int(code)
                elif code == 4:
                    dwell = True
                elif code in (90, 91):
                    absolute = code == 90
                elif code in (17, 21, 53, 54, 94):
                    pass
                else:
                    self._error(20)
                    return
            elif letter == "F":
                if value < 0:
                    self._error(4)
                    return
                feed = value
            elif letter == "P":
                p_value = value
            elif letter == "N":
                pass
            elif letter in self._axes:
                if letter in axis_words:
                    self._error(25)
                    return
                axis_words[letter] = value
            else:
                self._error(20)
                return
        self._absolute = absolute
        self._feed_mm_per_min = feed
        if motion is not None:
            self._motion_mode = motion
        if dwell:
            if p_value is None or p_value < 0:
                self._error(28)
                return
            self._dwell_s = p_value  # the ok comes when the dwell ends
            return
        if not axis_words:
            self._ok()
            return
        mode = self._motion_mode
        if mode == 1 and feed <= 0:
            self._error(22)
            return
        target = self._target(axis_words, absolute)
        if self.config.soft_limits and self._beyond_travel(target):
            self._critical_alarm(2, now)
            return
        rate = feed if mode == 1 else self.config.max_rate_mm_per_min
        self._plan(target, rate, jog=False, now=now)
        self._ok()

    def _jog(self, body: str, now: float) -> None:
        words = self._words(body)
        if isinstance(words, int):
            self._error(words)
            return
        absolute = self._absolute
        feed: float | None = None
        axis_words: dict[str, float] = {}
        for letter, value in words:
            if letter == "G":
                code = round(value, 1)
                if code in (90, 91):
                    absolute = code == 90
                elif code not in (20, 21, 53):
                    self._error(16)
                    return
            elif letter == "F":
                feed = value
            elif letter in self._axes:
                axis_words[letter] = value
            elif letter != "N":
                self._error(16)
                return
        if feed is None or feed <= 0:
            self._error(22)
            return
        if not axis_words:
            self._error(26)
            return
        target = self._target(axis_words, absolute)
        if self.config.soft_limits and self._beyond_travel(target):
            self._error(15)
            return
        self._plan(target, feed, jog=True, now=now)
        self._ok()

    def _default_settings(self) -> dict[int, str]:
        cfg = self.config
        settings = {
            0: "5",
            1: "25",
            2: "0",
            3: "0",
            4: "0",
            5: "0",
            6: "0",
            10: "511",
            11: "0.010",
            12: "0.002",
            13: "0",
        }
        settings.update(
            {
                20: "1" if cfg.soft_limits else "0",
                21: "1",
                22: "1",
                23: "0",
                24: "100.0",
                25: "2000.0",
                27: "1.000",
            }
        )
        for i, axis in enumerate(self._axes):
            low, high = cfg.travel.get(axis, (0.0, 0.0))
            settings[100 + i] = "80.000"
            settings[110 + i] = grbl.format_number(cfg.max_rate_mm_per_min)
            settings[120 + i] = "500.000"
            settings[130 + i] = grbl.format_number(high - low)
        return settings
