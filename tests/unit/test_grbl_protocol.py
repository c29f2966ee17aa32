"""GRBL 1.1 / grblHAL line grammar: parsing what controllers print, formatting it back."""

from __future__ import annotations

import pytest

from shared.protocols import grbl
from shared.protocols.grbl import MachineState


def test_status_report_seven_axes() -> None:
    line = "<Run|MPos:100.000,50.500,400.000,90.000,0.000,-5.000,12.000|Bf:30,900|FS:3000,0>"
    report = grbl.parse_line(line)
    assert isinstance(report, grbl.StatusReport)
    assert report.state == MachineState.RUN
    assert report.position() == {"X": 100.0, "Y": 50.5, "Z": 400.0, "A": 90.0, "B": 0.0, "C": -5.0, "U": 12.0}
    assert (report.planner_blocks_free, report.rx_bytes_free) == (30, 900)
    assert report.feed_mm_per_min == 3000
    assert grbl.parse_line(report.to_line()) == report


@pytest.mark.parametrize(
    ("text", "state", "substate"),
    [
        ("<Hold:0|MPos:0,0,0>", MachineState.HOLD, 0),
        ("<Door:1|MPos:0,0,0>", MachineState.DOOR, 1),
        ("<Jog|MPos:0,0,0>", MachineState.JOG, None),
        ("<Home|MPos:0,0,0>", MachineState.HOME, None),
        ("<Alarm|MPos:0,0,0|Pn:XZ>", MachineState.ALARM, None),
        ("<Idle|WPos:1,2,3|WCO:0,0,0>", MachineState.IDLE, None),
    ],
)
def test_states_and_substates(text: str, state: MachineState, substate: int | None) -> None:
    report = grbl.parse_line(text)
    assert isinstance(report, grbl.StatusReport)
    assert (report.state, report.substate) == (state, substate)


def test_acks_and_push_lines() -> None:
    assert grbl.parse_line("ok") == grbl.Ok()
    err = grbl.parse_line("error:11")
    assert isinstance(err, grbl.ErrorLine) and err.code == 11 and "characters per line" in err.text
    alarm = grbl.parse_line("ALARM:3")
    assert isinstance(alarm, grbl.AlarmLine) and "Reset while in motion" in alarm.text
    assert grbl.parse_line("[MSG:'$H'|'$X' to unlock]") == grbl.MessageLine("'$H'|'$X' to unlock")


def test_build_info_lines() -> None:
    opt = grbl.parse_line("[OPT:VNMHSL,35,1024,7]")
    assert isinstance(opt, grbl.OptionsLine)
    assert (opt.options, opt.planner_blocks, opt.rx_buffer_bytes) == ("VNMHSL", 35, 1024)
    assert grbl.parse_line("[OPT:V,15,128]") == grbl.OptionsLine("V", 15, 128)
    assert grbl.parse_line("[AXS:7:XYZABCU]") == grbl.AxesLine(7, "XYZABCU")
    assert grbl.parse_line("[VER:1.1f.20240101:]") == grbl.FeedbackLine("VER", "1.1f.20240101:")
    assert grbl.parse_line("$130=3000.000") == grbl.SettingLine(130, "3000.000")


@pytest.mark.parametrize(
    "text",
    [
        "GrblHAL 1.1f ['$' or '$' for help]",
        "GrblHAL 1.1f ['$' or '$HELP' for help]",
        "Grbl 1.1h ['$' for help]",
    ],
)
def test_banners(text: str) -> None:
    banner = grbl.parse_line(text)
    assert isinstance(banner, grbl.Banner)
    assert banner.to_line() == text


def test_unknown_lines_are_not_acks() -> None:
    for text in ["okay", "<Bogus|MPos:1>", "<Idle|MPos:a,b>", "error:", "hello"]:
        assert isinstance(grbl.parse_line(text), grbl.UnknownLine), text


def test_code_tables_cover_the_documented_codes() -> None:
    assert all(code in grbl.ERROR_CODES for code in (1, 2, 3, 8, 9, 11, 15, 20, 22, 33, 38))
    assert all(code in grbl.ALARM_CODES for code in range(1, 10))
    assert grbl.error_text(999) == "unknown error 999"


def test_realtime_bytes() -> None:
    for byte in (grbl.STATUS_QUERY, grbl.FEED_HOLD, grbl.CYCLE_START, grbl.SOFT_RESET, grbl.JOG_CANCEL):
        assert grbl.is_realtime_byte(byte[0])
    assert not grbl.is_realtime_byte(ord("G"))


def test_axis_words_in_controller_order() -> None:
    assert grbl.format_axis_words({"U": 1, "X": 10.5, "A": -0.0001}) == "X10.500 A0.000 U1.000"
