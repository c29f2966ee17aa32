"""The embedded-default deployment: which processes `leafgrasp up` starts, with what command and environment.

docker-compose.yml describes the same deployment for containers; `tests/unit/test_compose.py`
keeps the two in agreement (same services, same commands, same environment variables — only
addresses and paths differ between a laptop and a compose network).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from services.site.supervisor import ChildSpec
from shared.zenoh_io.access import credentials_path, user_for

__all__ = ["GantryPorts", "StackLayout", "gantry_ports", "ros2_bridge_port", "stack_specs", "service_command",
           "TRAINER_PORT", "ROUTER_PORT", "SERVICES", "OPS_PORT"]

ROUTER_PORT = 7447
TRAINER_PORT = 8104
OPS_PORT = 8100
# Per-gantry services, in start order; the trainer and the router are site-wide.
SERVICES = ("sim", "perception", "grasp", "motion")


@dataclass(frozen=True)
class GantryPorts:
    perception: int
    grasp: int
    motion: int
    sim: int


def gantry_ports(index: int, port_offset: int = 0) -> GantryPorts:
    """Gantry 1 uses the CONTRACTS.md defaults (8101–8105); gantry k adds 10·(k−1)."""
    offset = 10 * (index - 1) + port_offset
    return GantryPorts(8101 + offset, 8102 + offset, 8103 + offset, 8105 + offset)


def ros2_bridge_port(index: int, port_offset: int = 0) -> int:
    """The ROS 2 bridge of gantry k (`leafgrasp up --ros2-domain D`): 8106 + 10·(k−1) (+ the layout's offset)."""
    return 8106 + 10 * (index - 1) + port_offset


@dataclass(frozen=True)
class StackLayout:
    root: Path  # runtime folder: data of every service, keys, logs
    gantries: int = 1
    host: str = "127.0.0.1"
    extra_env: dict[str, str] = field(default_factory=dict)
    # Added to every port (router, services): a second stack on one machine (tests beside a running site).
    port_offset: int = 0
    ros2_domain: int | None = None  # a ROS 2 bridge beside each gantry, in this ROS 2 domain

    @property
    def router_port(self) -> int:
        return ROUTER_PORT + self.port_offset

    @property
    def trainer_port(self) -> int:
        return TRAINER_PORT + self.port_offset

    @property
    def ops_port(self) -> int:
        return OPS_PORT + self.port_offset

    @property
    def keys_dir(self) -> Path:
        return self.root / "keys"

    @property
    def zenoh_dir(self) -> Path:
        """Zenoh credentials (0700; one 0600 file per service, the router's dictionary)."""
        return self.root / "zenoh"

    def zenoh_credentials(self, service: str, gantry_id: str | None = None) -> Path:
        return credentials_path(self.zenoh_dir, user_for(service, gantry_id))

    @property
    def gantry_ids(self) -> list[str]:
        return [f"g{i}" for i in range(1, self.gantries + 1)]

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
    ports = gantry_ports(index, layout.port_offset)
    data = layout.gantry_dir(gid)
    common = {
        "LEAFGRASP_GANTRY_ID": gid,
        "LEAFGRASP_ZENOH_CONNECT": f"tcp/{layout.host}:{layout.router_port}",
        "LEAFGRASP_ENVIRONMENT": "development",
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(data),
        **layout.extra_env,
    }
    gantry_link, gripper_link = str(data / "sim" / "gantry"), str(data / "sim" / "gripper")
    def creds(service: str) -> dict[str, str]:
        return {"LEAFGRASP_ZENOH_CREDENTIALS": str(layout.zenoh_credentials(service, gid))}

    # The sim's camera reads ahead the views motion will take: from motion's imaging height.
    key = "LEAFGRASP_MOTION_IMAGING_HEIGHT_M"
    imaging_height = layout.extra_env.get(key, os.environ.get(key))
    sim_extra = {} if imaging_height is None else {"LEAFGRASP_SIM_IMAGING_HEIGHT_M": imaging_height}
    return {
        "sim": {**common, "LEAFGRASP_SIM_HTTP_PORT": str(ports.sim), "LEAFGRASP_SIM_GANTRY_LINK": gantry_link,
                "LEAFGRASP_SIM_GRIPPER_LINK": gripper_link, "LEAFGRASP_SIM_BED_SEED": str(index), **sim_extra},
        "perception": {**common, "LEAFGRASP_PERCEPTION_HTTP_PORT": str(ports.perception),
                       "LEAFGRASP_PERCEPTION_CAMERA": "sim",
                       "LEAFGRASP_PERCEPTION_SIM_URL": f"http://{layout.host}:{ports.sim}", **creds("perception")},
        "grasp": {**common, "LEAFGRASP_GRASP_HTTP_PORT": str(ports.grasp),
                  "LEAFGRASP_GRASP_PUBLIC_KEY": str(layout.public_key), **creds("grasp")},
        "motion": {**common, "LEAFGRASP_MOTION_HTTP_PORT": str(ports.motion),
                   "LEAFGRASP_MOTION_GANTRY_PORT": gantry_link, "LEAFGRASP_MOTION_GRIPPER_PORT": gripper_link,
                   # The gripper here is the sim's XM430 emulator: it answers from a Python thread
                   # sharing the cores (a status packet missed the 50 ms a real servo gets, in 4 of
                   # 10 demo runs beside a CPU hog), so it gets the emulator's time, as the tests do.
                   "LEAFGRASP_MOTION_GRIPPER_REPLY_TIMEOUT_S": "0.25",
                   "LEAFGRASP_MOTION_PLAN_SOURCE": "zenoh", **creds("motion")},
    }


def trainer_env(layout: StackLayout) -> dict[str, str]:
    return {
        "LEAFGRASP_ZENOH_CONNECT": f"tcp/{layout.host}:{layout.router_port}",
        "LEAFGRASP_ENVIRONMENT": "development",
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(layout.root / "trainer"),
        "LEAFGRASP_TRAINER_HTTP_PORT": str(layout.trainer_port),
        "LEAFGRASP_TRAINER_DATA_DIR": str(layout.root / "trainer"),
        "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH": str(layout.private_key),
        "LEAFGRASP_ZENOH_CREDENTIALS": str(layout.zenoh_credentials("trainer")),
        **layout.extra_env,
    }


def ops_env(layout: StackLayout) -> dict[str, str]:
    return {
        "LEAFGRASP_ZENOH_CONNECT": f"tcp/{layout.host}:{layout.router_port}",
        "LEAFGRASP_ENVIRONMENT": "development",
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(layout.root / "ops"),
        "LEAFGRASP_OPS_HTTP_PORT": str(layout.ops_port),
        "LEAFGRASP_ZENOH_CREDENTIALS": str(layout.zenoh_credentials("ops")),
        **layout.extra_env,
    }


def stack_specs(layout: StackLayout, python: str = sys.executable) -> list[ChildSpec]:
    """Router, then per gantry sim → perception → grasp → motion, then the trainer and the ops
    API/dashboard (which finds the gantries by itself)."""
    base = f"http://{layout.host}"
    # The router admits only the users whose credentials `up.ensure_keys` wrote, each with its grants.
    router_argv = (python, *service_command("router"), "--listen", f"tcp/{layout.host}:{layout.router_port}",
                   "--auth-dir", str(layout.zenoh_dir))
    specs = [ChildSpec("router", router_argv, {}, tcp_port=layout.router_port)]
    for index in range(1, layout.gantries + 1):
        envs = _gantry_env(layout, index)
        ports = gantry_ports(index, layout.port_offset)
        for service in SERVICES:
            port = getattr(ports, service)
            specs.append(ChildSpec(f"g{index}-{service}", (python, *service_command(service)), envs[service],
                                   health_url=f"{base}:{port}/healthz", start_timeout_s=90.0))
        if layout.ros2_domain is not None:
            bridge_port = ros2_bridge_port(index, layout.port_offset)
            bridge_env = {**envs["motion"], "LEAFGRASP_ROS2_BRIDGE_HTTP_PORT": str(bridge_port),
                          "LEAFGRASP_ROS2_BRIDGE_DOMAIN": str(layout.ros2_domain)}
            bridge_env = {k: v for k, v in bridge_env.items() if not k.startswith("LEAFGRASP_MOTION_")}
            bridge_env["LEAFGRASP_ZENOH_CREDENTIALS"] = str(layout.zenoh_credentials("ros2_bridge", f"g{index}"))
            specs.append(ChildSpec(f"g{index}-ros2_bridge", (python, *service_command("ros2_bridge")), bridge_env,
                                   health_url=f"{base}:{bridge_port}/healthz", start_timeout_s=60.0))
    specs.append(ChildSpec("trainer", (python, *service_command("trainer")), trainer_env(layout),
                           health_url=f"{base}:{layout.trainer_port}/healthz", start_timeout_s=120.0))
    specs.append(ChildSpec("ops", (python, *service_command("ops")), ops_env(layout),
                           health_url=f"{base}:{layout.ops_port}/healthz", start_timeout_s=60.0))
    return specs
