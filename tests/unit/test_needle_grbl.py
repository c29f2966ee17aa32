"""Needle on the U axis: stroke to depth, controller-side dwell, return."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
from pydantic import ValidationError

from services.motion.config import MotionSettings
from services.motion.devices import make_gantry, make_gripper, make_needle
from services.motion.dynamixel_gripper import DynamixelGripper
from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.motion.grbl_needle import GrblNeedle, GrblNeedleConfig
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from shared.errors import BadInput, UnsafeCommand


@pytest.fixture
def rig() -> Iterator[tuple[GrblEmulator, GrblDriver]]:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    drv = GrblDriver(GrblConfig(port=emu.port, banner_wait_s=0.05, command_timeout_s=1.0))
    drv.connect()
    yield emu, drv
    drv.close()
    emu.stop()


def test_sample_strokes_dwells_and_returns(rig: tuple[GrblEmulator, GrblDriver]) -> None:
    emu, drv = rig
    drv.home()
    needle = GrblNeedle(drv, GrblNeedleConfig(stroke_feed_mm_per_min=1200, return_feed_mm_per_min=2400))
    needle.connect()
    deepest = [0.0]
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.01):
            deepest[0] = max(deepest[0], emu.position()["U"])

    watcher = threading.Thread(target=watch, name="needle-watch", daemon=True)
    watcher.start()
    try:
        result = needle.sample(8.0, 0.2)
    finally:
        stop.set()
        watcher.join()
    # 8 mm at 20 mm/s (0.4 s) + 0.2 s dwell + 8 mm at 40 mm/s (0.2 s)
    assert result.duration_s >= 0.8
    assert deepest[0] == pytest.approx(8.0)
    assert emu.position()["U"] == pytest.approx(0.0)
    lines = [x for x in emu.snapshot_stats().lines if "U" in x or x.startswith("G4")]
    assert lines == ["G90 G1 U8.000 F1200.0", "G4 P0.200", "G90 G1 U0.000 F2400.0"]
    assert len(result.command_ids) == 3


def test_needle_refuses_unsafe_strokes_before_sending(rig: tuple[GrblEmulator, GrblDriver]) -> None:
    emu, drv = rig
    needle = GrblNeedle(drv, GrblNeedleConfig(max_depth_mm=50.0))
    with pytest.raises(UnsafeCommand, match="not homed"):
        needle.sample(5.0, 0.1)
    drv.home()
    with pytest.raises(UnsafeCommand, match="outside"):
        needle.sample(40.0, 0.1)  # within the needle's own maximum, beyond the U axis limit
    with pytest.raises(BadInput):
        needle.sample(-1.0, 0.1)
    with pytest.raises(BadInput):
        needle.sample(5.0, 100.0)
    assert not any("U" in x for x in emu.snapshot_stats().lines)


def test_devices_are_built_by_config_name(rig: tuple[GrblEmulator, GrblDriver]) -> None:
    emu, drv = rig
    settings = MotionSettings(gantry_port=emu.port, gripper_port="/dev/null-gripper", gripper_id=3)
    gantry = make_gantry(settings)
    assert isinstance(gantry, GrblDriver) and not gantry.is_connected and gantry.config.port == emu.port
    needle = make_needle(settings, drv)
    assert isinstance(needle, GrblNeedle) and needle.config == GrblNeedleConfig()
    gripper = make_gripper(settings)
    assert isinstance(gripper, DynamixelGripper) and gripper.config.dxl_id == 3 and not gripper.is_connected
    with pytest.raises(ValidationError, match="gantry_driver"):
        MotionSettings(gantry_driver="marlin")
    with pytest.raises(BadInput, match="grbl gantry"):
        make_needle(settings, object())  # type: ignore[arg-type]
