"""GRBL 1.1 / grblHAL line grammar: what a controller prints, parsed and formatted.

One implementation for the gantry driver (parse) and the grblHAL emulator (format). Covers the
status report ``<Idle|MPos:…|Bf:…|FS:…>``, ``ok``, ``error:N``, ``ALARM:N``, ``[MSG:…]``,
``[OPT:…]``, ``[AXS:…]`` and other ``[TAG:…]`` feedback, the start-up banner and ``$N=V``
settings, plus the error/alarm code tables and the real-time command bytes.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

__all__ = [
    "AXES",
    "STATUS_QUERY",
    "FEED_HOLD",
    "CYCLE_START",
    "SOFT_RESET",
    "JOG_CANCEL",
    "is_realtime_byte",
    "MachineState",
    "ERROR_CODES",
    "ALARM_CODES",
    "error_text",
    "alarm_text",
    "Ok",
    "ErrorLine",
    "AlarmLine",
    "StatusReport",
    "MessageLine",
    "OptionsLine",
    "AxesLine",
    "FeedbackLine",
    "Banner",
    "SettingLine",
    "UnknownLine",
    "GrblLine",
    "parse_line",
    "format_number",
    "format_axis_words",
    "positions_to_tuple",
]

# The gantry's axes in controller order: X Y Z (mm), A B C wrist yaw/pitch/roll (deg), U needle (mm).
AXES = "XYZABCU"

# Real-time commands: single bytes the controller picks out of the stream immediately; they never
# enter the RX buffer and get no `ok`.
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"
JOG_CANCEL = b"\x85"


def is_realtime_byte(byte: int) -> bool:
    """True for ``?``, ``!``, ``~``, 0x18 and the extended range 0x80–0xFF (GRBL 1.1 reserves it)."""
    return byte in (0x3F, 0x21, 0x7E, 0x18) or byte >= 0x80


class MachineState(enum.StrEnum):
    IDLE = "Idle"
    RUN = "Run"
    HOLD = "Hold"
    JOG = "Jog"
    ALARM = "Alarm"
    DOOR = "Door"
    CHECK = "Check"
    HOME = "Home"
    SLEEP = "Sleep"
    TOOL = "Tool"


ERROR_CODES: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel. Command ignored.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "Two G-code commands that both require the use of the XYZ axis words were detected in the block.",
    25: "A G-code word was repeated in the block.",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected.",
    27: "N line number value is not within the valid range of 1 - 9,999,999.",
    28: "A G-code command was sent, but is missing some required P or L value words in the line.",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are not supported.",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be active.",
    31: "There are unused axis words in the block and G80 motion mode cancel is active.",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane.",
    33: "The motion command has an invalid target.",
    34: "A G2 or G3 arc, traced with the radius definition, had a mathematical error.",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK arc offset word.",
    36: "There are unused, leftover G-code words that aren't used by any command in the block.",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis.",
    38: "Tool number greater than max supported value.",
}

ALARM_CODES: dict[int, str] = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt. Re-homing is highly recommended.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained. Alarm may be unlocked.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely. Re-homing is highly recommended.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off.",
    9: "Homing fail. Could not find limit switch within search distance.",
    10: "EStop asserted. Clear and reset.",
    11: "Homing required. Execute homing command ($H) to continue.",
    12: "Limit switch engaged. Clear before continuing.",
    13: "Probe protection triggered. Clear before continuing.",
    17: "Motor fault.",
}


def error_text(code: int) -> str:
    return ERROR_CODES.get(code, f"unknown error {code}")


def alarm_text(code: int) -> str:
    return ALARM_CODES.get(code, f"unknown alarm {code}")


def format_number(value: float, decimals: int = 3) -> str:
    """A coordinate as GRBL prints and accepts it (fixed point; never ``-0.000``)."""
    text = f"{value:.{decimals}f}"
    if text.lstrip("-").strip("0.") == "":
        text = text.lstrip("-")
    return text


def format_axis_words(values: Mapping[str, float], decimals: int = 3) -> str:
    """``{"X": 10, "Y": 2.5}`` → ``"X10.000 Y2.500"`` in controller axis order."""
    order = {letter: i for i, letter in enumerate(AXES)}
    letters = sorted(values, key=lambda k: order.get(k.upper(), len(order)))
    return " ".join(f"{k.upper()}{format_number(values[k], decimals)}" for k in letters)


@dataclass(frozen=True)
class Ok:
    def to_line(self) -> str:
        return "ok"


@dataclass(frozen=True)
class ErrorLine:
    code: int

    @property
    def text(self) -> str:
        return error_text(self.code)

    def to_line(self) -> str:
        return f"error:{self.code}"


@dataclass(frozen=True)
class AlarmLine:
    code: int

    @property
    def text(self) -> str:
        return alarm_text(self.code)

    def to_line(self) -> str:
        return f"ALARM:{self.code}"


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


@dataclass(frozen=True)
class StatusReport:
    """A ``<…>`` status report. Positions are in controller axis order (mm / degrees)."""

    state: MachineState
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    planner_blocks_free: int | None = None
    rx_bytes_free: int | None = None
    feed_mm_per_min: float | None = None
    spindle_rpm: float | None = None
    pins: str | None = None
    extra: tuple[tuple[str, str], ...] = field(default_factory=tuple)

    def position(self, axes: str = AXES) -> dict[str, float] | None:
        """Machine position by axis letter, or None when the report carries no MPos."""
        if self.mpos is None:
            return None
        return dict(zip(axes, self.mpos, strict=False))

    def to_line(self, decimals: int = 3) -> str:
        state = self.state.value if self.substate is None else f"{self.state.value}:{self.substate}"
        parts = [state]
        if self.mpos is not None:
            parts.append("MPos:" + ",".join(format_number(v, decimals) for v in self.mpos))
        if self.wpos is not None:
            parts.append("WPos:" + ",".join(format_number(v, decimals) for v in self.wpos))
        if self.planner_blocks_free is not None and self.rx_bytes_free is not None:
            parts.append(f"Bf:{self.planner_blocks_free},{self.rx_bytes_free}")
        if self.feed_mm_per_min is not None:
            spindle = 0.0 if self.spindle_rpm is None else self.spindle_rpm
            parts.append(f"FS:{format_number(self.feed_mm_per_min, 0)},{format_number(spindle, 0)}")
        if self.pins:
            parts.append(f"Pn:{self.pins}")
        if self.wco is not None:
            parts.append("WCO:" + ",".join(format_number(v, decimals) for v in self.wco))
        parts.extend(f"{k}:{v}" for k, v in self.extra)
        return "<" + "|".join(parts) + ">"


@dataclass(frozen=True)
class MessageLine:
    """``[MSG:…]``: a human-readable notice pushed by the controller."""

    text: str

    def to_line(self) -> str:
        return f"[MSG:{self.text}]"


@dataclass(frozen=True)
class OptionsLine:
    """``[OPT:<letters>,<planner blocks>,<rx buffer bytes>[,…]]`` from ``$I``."""

    options: str
    planner_blocks: int | None = None
    rx_buffer_bytes: int | None = None
    extra: tuple[str, ...] = ()

    def to_line(self) -> str:
        values = [self.options]
        if self.planner_blocks is not None:
            values.append(str(self.planner_blocks))
            if self.rx_buffer_bytes is not None:
                values.append(str(self.rx_buffer_bytes))
                values.extend(self.extra)
        return "[OPT:" + ",".join(values) + "]"


@dataclass(frozen=True)
class AxesLine:
    """grblHAL's ``[AXS:<count>:<letters>]`` from ``$I``."""

    count: int
    letters: str

    def to_line(self) -> str:
        return f"[AXS:{self.count}:{self.letters}]"


@dataclass(frozen=True)
class FeedbackLine:
    """Any other ``[TAG:body]`` line (``[VER:…]``, ``[GC:…]``, ``[FIRMWARE:…]``, …)."""

    tag: str
    body: str

    def to_line(self) -> str:
        return f"[{self.tag}:{self.body}]"


@dataclass(frozen=True)
class Banner:
    """The start-up line, printed at power-on and after every soft reset."""

    firmware: str = "GrblHAL"
    version: str = "1.1f"
    help_text: str = "'$' or '$HELP' for help"

    def to_line(self) -> str:
        return f"{self.firmware} {self.version} [{self.help_text}]"


@dataclass(frozen=True)
class SettingLine:
    """``$N=V`` from ``$$``."""

    number: int
    value: str

    def to_line(self) -> str:
        return f"${self.number}={self.value}"


@dataclass(frozen=True)
class UnknownLine:
    text: str

    def to_line(self) -> str:
        return self.text


GrblLine = (
    Ok
    | ErrorLine
    | AlarmLine
    | StatusReport
    | MessageLine
    | OptionsLine
    | AxesLine
    | FeedbackLine
    | Banner
    | SettingLine
    | UnknownLine
)

_BANNER_RE = re.compile(r"^(Grbl(?:HAL)?)\s+(\S+)\s*\[(.*)\]\s*$", re.IGNORECASE)
_CODE_RE = re.compile(r"^(error|ALARM):(\d+)$", re.IGNORECASE)
_SETTING_RE = re.compile(r"^\$(\d+)=(.*)$")
_FEEDBACK_RE = re.compile(r"^\[([A-Za-z][A-Za-z0-9_]*):(.*)\]$")
_STATES = {s.value.lower(): s for s in MachineState}


def _parse_status(body: str) -> StatusReport | UnknownLine:
    fields = body.split("|")
    state_text, _, sub = fields[0].partition(":")
    state = _STATES.get(state_text.lower())
    if state is None:
        return UnknownLine(f"<{body}>")
    mpos = wpos = wco = None
    blocks = rx = None
    feed = spindle = None
    pins = None
    extra: list[tuple[str, str]] = []
    try:
        for item in fields[1:]:
            key, _, value = item.partition(":")
            if key == "MPos":
                mpos = _floats(value)
            elif key == "WPos":
                wpos = _floats(value)
            elif key == "WCO":
                wco = _floats(value)
            elif key == "Bf":
                blocks_text, rx_text = value.split(",")[:2]
                blocks, rx = int(blocks_text), int(rx_text)
            elif key in ("FS", "F"):
                numbers = _floats(value)
                feed = numbers[0]
                spindle = numbers[1] if len(numbers) > 1 else None
            elif key == "Pn":
                pins = value
            else:
                extra.append((key, value))
    except ValueError:
        return UnknownLine(f"<{body}>")
    return StatusReport(
        state=state,
        substate=int(sub) if sub.isdigit() else None,
        mpos=mpos,
        wpos=wpos,
        wco=wco,
        planner_blocks_free=blocks,
        rx_bytes_free=rx,
        feed_mm_per_min=feed,
        spindle_rpm=spindle,
        pins=pins,
        extra=tuple(extra),
    )


def _parse_feedback(tag: str, body: str) -> GrblLine:
    if tag == "MSG":
        return MessageLine(body)
    if tag == "OPT":
        parts = body.split(",")
        numbers: list[int | None] = []
        for text in parts[1:3]:
            numbers.append(int(text) if text.strip().isdigit() else None)
        while len(numbers) < 2:
            numbers.append(None)
        return OptionsLine(parts[0], numbers[0], numbers[1], tuple(parts[3:]))
    if tag == "AXS":
        count, _, letters = body.partition(":")
        if count.isdigit():
            return AxesLine(int(count), letters)
    return FeedbackLine(tag, body)


def parse_line(text: str) -> GrblLine:
    """Classify one line printed by the controller (without its line ending)."""
    line = text.strip()
    if line == "ok":
        return Ok()
    if line.startswith("<") and line.endswith(">"):
        return _parse_status(line[1:-1])
    match = _CODE_RE.match(line)
    if match:
        code = int(match.group(2))
        return ErrorLine(code) if match.group(1).lower() == "error" else AlarmLine(code)
    match = _FEEDBACK_RE.match(line)
    if match:
        return _parse_feedback(match.group(1), match.group(2))
    match = _SETTING_RE.match(line)
    if match:
        return SettingLine(int(match.group(1)), match.group(2))
    match = _BANNER_RE.match(line)
    if match:
        return Banner(match.group(1), match.group(2), match.group(3))
    return UnknownLine(line)


def positions_to_tuple(position: Mapping[str, float], axes: Sequence[str] = AXES) -> tuple[float, ...]:
    """Axis-letter mapping → tuple in `axes` order (missing axes are 0)."""
    return tuple(float(position.get(a, 0.0)) for a in axes)
