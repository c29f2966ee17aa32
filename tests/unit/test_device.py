"""The device lifecycle every driver shares (`shared.device`)."""

from __future__ import annotations

import pytest

from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from services.motion.needle import Needle
from services.perception.cameras import StereoCamera
from shared.device import Device, requires_connection
from shared.errors import DeviceNotConnected


class Lamp(Device):
    def __init__(self) -> None:
        self.on = False

    def connect(self) -> None:
        self.on = True

    def close(self) -> None:
        self.on = False

    @property
    def is_connected(self) -> bool:
        return self.on

    @requires_connection
    def blink(self) -> str:
        return "blink"


def test_motion_devices_and_cameras_share_one_base() -> None:
    for kind in (GantryController, Gripper, Needle, StereoCamera):
        assert issubclass(kind, Device)


def test_context_manager_connects_and_always_closes() -> None:
    lamp = Lamp()
    with pytest.raises(RuntimeError), lamp as same:
        assert same is lamp and repr(lamp) == "<Lamp connected>"
        assert lamp.blink() == "blink"
        raise RuntimeError("boom")
    assert not lamp.is_connected and repr(lamp) == "<Lamp disconnected>"


def test_guard_names_the_device() -> None:
    with pytest.raises(DeviceNotConnected, match="^Lamp is not connected$"):
        Lamp().blink()
