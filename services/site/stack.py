"""The embedded-default deployment: which processes `leafgrasp up` starts, with what command and environment.

docker-compose.yml describes the same deployment for containers; `tests/unit/test_compose.py`
keeps the two in agreement (same services, same commands, same environment variables — only
addresses and paths differ between a laptop and a compose network).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from services.site.supervisor import ChildSpec

__all__ = ["GantryPorts", "StackLayout", "gantry_ports", "ros2_bridge_port", "stack_specs", "service_command",
           "TRAINER_PORT", "ROUTER_PORT", "SERVICES"]

ROUTER_PORT = 7447
TRAINER_PORT = 8104
# Per-gantry services, in start order; the trainer and the router are site-wide.
SERVICES = ("sim", "perception", "grasp", "motion")


@dataclass(frozen=True)
class GantryPorts:
    perception: int
    grasp: int
    motion: int
    sim: int


def gantry_ports(index: int) -> GantryPorts:
    """Gantry 1 uses the CONTRACTS.md defaults (8101–8105); gantry k adds 10·(k−1)."""
    offset = 10 * (index - 1)
    return GantryPorts(8101 + offset, 8102 + offset, 8103 + offset, 8105 + offset)


def ros2_bridge_port(index: int) -> int:
    """The ROS 2 bridge of gantry k (`leafgrasp up --ros2-domain D`): 8106 + 10·(k−1)."""
    return 8106 + 10 * (index - 1)


@dataclass(frozen=True)
class StackLayout:
    root: Path  # runtime folder: data of every service, keys, logs
    gantries: int = 1
    host: str = "127.0.0.1"
    extra_env: dict[str, str] = field(default_factory=dict)
    ros2_domain: int | None = None  # a ROS 2 bridge beside each gantry, in this ROS 2 domain

    @property
    def keys_dir(self) -> Path:
        return self.root / "keys"

    @property
    def private_key(self) -> Path:
        return self.keys_dir / "release_signing_key.pem"

    @property
    def public_key(self) -> Path:
        return self.keys_dir / "release_signing_key.pub.pem"

    def gantry_dir(self, gantry_id: str) -> Path:
        return self.root / gantry_id


def service_command(service: str) -> tuple[str, ...]:
    """The same module entry point in a container (`python -m …`) and here."""
    if service == "router":
        return ("-m", "shared.router")
    return ("-m", f"services.{service}")


def _gantry_env(layout: StackLayout, index: int) -> dict[str, dict[str, str]]:
    gid = f"g{index}"
    ports = gantry_ports(index)
    data = layout.gantry_dir(gid)
    common = {
        "LEAFGRASP_GANTRY_ID": gid,
        "LEAFGRASP_ZENOH_CONNECT": f"tcp/{layout.host}:{ROUTER_PORT}",
        "LEAFGRASP_ENVIRONMENT": "development",
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(data),
        **layout.extra_env,
    }
    gantry_link, gripper_link = str(data / "sim" / "gantry"), str(data / "sim" / "gripper")
    return {
        "sim": {**common, "LEAFGRASP_SIM_HTTP_PORT": str(ports.sim), "LEAFGRASP_SIM_GANTRY_LINK": gantry_link,
                "LEAFGRASP_SIM_GRIPPER_LINK": gripper_link, "LEAFGRASP_SIM_BED_SEED": str(index)},
        "perception": {**common, "LEAFGRASP_PERCEPTION_HTTP_PORT": str(ports.perception),
                       "LEAFGRASP_PERCEPTION_CAMERA": "sim",
                       "LEAFGRASP_PERCEPTION_SIM_URL": f"http://{layout.host}:{ports.sim}"},
        "grasp": {**common, "LEAFGRASP_GRASP_HTTP_PORT": str(ports.grasp),
                  "LEAFGRASP_GRASP_PUBLIC_KEY": str(layout.public_key)},
        "motion": {**common, "LEAFGRASP_MOTION_HTTP_PORT": str(ports.motion),
                   "LEAFGRASP_MOTION_GANTRY_PORT": gantry_link, "LEAFGRASP_MOTION_GRIPPER_PORT": gripper_link,
                   "LEAFGRASP_MOTION_PLAN_SOURCE": "zenoh"},
    }


def trainer_env(layout: StackLayout) -> dict[str, str]:
    return {
        "LEAFGRASP_ZENOH_CONNECT": f"tcp/{layout.host}:{ROUTER_PORT}",
        "LEAFGRASP_ENVIRONMENT": "development",
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(layout.root / "trainer"),
        "LEAFGRASP_TRAINER_HTTP_PORT": str(TRAINER_PORT),
        "LEAFGRASP_TRAINER_DATA_DIR": str(layout.root / "trainer"),
        "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH": str(layout.private_key),
        **layout.extra_env,
    }


def stack_specs(layout: StackLayout, python: str = sys.executable) -> list[ChildSpec]:
    """Router, then per gantry sim → perception → grasp → motion, then the trainer."""
    base = f"http://{layout.host}"
    specs = [ChildSpec("router", (python, *service_command("router"), "--listen", f"tcp/{layout.host}:{ROUTER_PORT}"),
                       {}, tcp_port=ROUTER_PORT)]
    for index in range(1, layout.gantries + 1):
        envs = _gantry_env(layout, index)
        ports = gantry_ports(index)
        for service in SERVICES:
            port = getattr(ports, service)
            specs.append(ChildSpec(f"g{index}-{service}", (python, *service_command(service)), envs[service],
                                   health_url=f"{base}:{port}/healthz", start_timeout_s=90.0))
        if layout.ros2_domain is not None:
            bridge_env = {**envs["motion"], "LEAFGRASP_ROS2_BRIDGE_HTTP_PORT": str(ros2_bridge_port(index)),
                          "LEAFGRASP_ROS2_BRIDGE_DOMAIN": str(layout.ros2_domain)}
            bridge_env = {k: v for k, v in bridge_env.items() if not k.startswith("LEAFGRASP_MOTION_")}
            specs.append(ChildSpec(f"g{index}-ros2_bridge", (python, *service_command("ros2_bridge")), bridge_env,
                                   health_url=f"{base}:{ros2_bridge_port(index)}/healthz", start_timeout_s=60.0))
    specs.append(ChildSpec("trainer", (python, *service_command("trainer")), trainer_env(layout),
                           health_url=f"{base}:{TRAINER_PORT}/healthz", start_timeout_s=120.0))
    return specs
