"""`leafgrasp up --ros2-domain D`: one bridge per gantry, after that gantry's services, on its own port."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cli import build_parser
from services.cli import main as leafgrasp
from services.site.stack import StackLayout, ros2_bridge_port, stack_specs


def test_no_bridge_unless_asked(tmp_path: Path) -> None:
    assert not [s for s in stack_specs(StackLayout(root=tmp_path, gantries=2)) if "ros2" in s.name]


def test_a_bridge_beside_each_gantry(tmp_path: Path) -> None:
    specs = stack_specs(StackLayout(root=tmp_path, gantries=2, ros2_domain=7))
    names = [s.name for s in specs]
    for index in (1, 2):
        name = f"g{index}-ros2_bridge"
        assert names.index(name) == names.index(f"g{index}-motion") + 1
        spec = specs[names.index(name)]
        assert spec.argv[1:] == ("-m", "services.ros2_bridge")
        assert spec.env["LEAFGRASP_GANTRY_ID"] == f"g{index}"
        assert spec.env["LEAFGRASP_ROS2_BRIDGE_DOMAIN"] == "7"
        assert spec.env["LEAFGRASP_ROS2_BRIDGE_HTTP_PORT"] == str(ros2_bridge_port(index))
        assert spec.health_url == f"http://127.0.0.1:{ros2_bridge_port(index)}/healthz"
        assert not [k for k in spec.env if k.startswith("LEAFGRASP_MOTION_")]
    assert ros2_bridge_port(1) == 8106 and ros2_bridge_port(2) == 8116


def test_the_flags_parse() -> None:
    args = build_parser().parse_args(["up", "--ros2-domain", "3"])
    assert args.ros2_domain == 3
    args = build_parser().parse_args(["record", "--out", "x.mcap", "--duration", "5", "--gantry", "g2"])
    assert (args.out, args.duration, args.gantry) == (Path("x.mcap"), 5.0, "g2")


@pytest.mark.parametrize("argv", [["up", "--ros2-domain", "300"], ["replay", "/nonexistent.mcap"]])
def test_bad_arguments_exit_2(argv: list[str]) -> None:
    assert leafgrasp(argv) == 2


def test_the_bridge_port_follows_the_layout_offset(tmp_path: Path) -> None:
    specs = stack_specs(StackLayout(root=tmp_path, ros2_domain=0, port_offset=1000))
    bridge = next(s for s in specs if s.name == "g1-ros2_bridge")
    assert bridge.env["LEAFGRASP_ROS2_BRIDGE_HTTP_PORT"] == "9106" == str(ros2_bridge_port(1, 1000))
    assert bridge.env["LEAFGRASP_ZENOH_CONNECT"].endswith(":8447")
