"""The Zenoh grants table, the ACL built from it, credentials files and the stack's use of them."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from services.site.stack import StackLayout, stack_specs
from shared.settings import ServiceSettings
from shared.zenoh_io.access import (
    GANTRY_SERVICES,
    ROUTER_DICTIONARY,
    Role,
    acl_config,
    credentials_path,
    generate_credentials,
    grants_for,
    load_credentials,
    parse_user,
    permits,
    read_dictionary,
    user_for,
)
from shared.zenoh_io.keys import (
    SiteTopic,
    Topic,
    alive_key,
    alive_pattern,
    every_gantry,
    http_key,
    key_for,
    site_key,
)

PRODUCERS, CONSUMERS = {Role.PUBLISH, Role.SERVE}, {Role.SUBSCRIBE, Role.QUERY}
EVERYONE = [(s, "g1") for s in GANTRY_SERVICES] + [("trainer", None), ("operator", None)]  # ops: the operator's grants


@pytest.mark.parametrize("key", [key_for("g1", t) for t in Topic] + [site_key(t) for t in SiteTopic])
def test_every_key_has_exactly_one_producing_service_and_a_consumer(key: str) -> None:
    producers = [s for s, g in EVERYONE for r in PRODUCERS if permits(s, g, r, key)]
    consumers = [s for s, g in EVERYONE for r in CONSUMERS if permits(s, g, r, key)]
    assert len(producers) == 1, (key, producers)  # e.g. grasp/plan_request: grasp, no one else
    assert consumers, key


def test_the_sensitive_keys_belong_to_one_service_each() -> None:
    def who(role: Role, key: str) -> list[str]:
        return [s for s, g in EVERYONE if permits(s, g, role, key)]

    assert who(Role.PUBLISH, key_for("g1", Topic.MOTION_ESTOP)) == ["operator"]
    assert who(Role.SERVE, key_for("g1", Topic.GRASP_PLAN_REQUEST)) == ["grasp"]
    assert who(Role.SERVE, key_for("g1", Topic.GRASP_SAMPLES)) == ["grasp"]
    assert who(Role.PUBLISH, key_for("g1", Topic.MOTION_OUTCOME)) == ["motion"]
    assert who(Role.PUBLISH, site_key(SiteTopic.MODELS_GRASPCNN)) == ["trainer"]
    assert who(Role.TOKEN, "leafgrasp/g1/alive/grasp") == ["grasp"]
    # A gantry's services reach their own gantry only.
    assert not permits("grasp", "g1", Role.SERVE, key_for("g2", Topic.GRASP_PLAN_REQUEST))


def test_the_acl_denies_by_default_and_names_each_user() -> None:
    users = [user_for(s, g) for s, g in EVERYONE]
    acl = acl_config(users)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert sorted(s["id"] for s in acl["subjects"]) == sorted(users)
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    for policy in acl["policies"]:
        (user,) = policy["subjects"]
        service, gantry = parse_user(user)
        granted = {g.key_expr for g in grants_for(service, gantry)}
        used = {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]}
        assert used == granted, user
    # The operator may e-stop; nobody else may put there.
    estop = key_for("g1", Topic.MOTION_ESTOP)
    putters = {p["subjects"][0] for p in acl["policies"]
               for rid in p["rules"] if "put" in rules[rid]["messages"] and rules[rid]["flows"] == ["ingress"]
               and any(k in (estop, "leafgrasp/*/motion/estop") for k in rules[rid]["key_exprs"])}
    assert putters == {"operator"}


def test_the_ops_service_may_do_what_it_does_on_zenoh() -> None:
    """services/ops: discovery by liveliness, the gantries' state, plans and models, every
    service's HTTP address (the gantries' and the trainer's), e-stops; its own address served."""
    def ops(role: Role, key: str) -> bool:
        return permits("ops", None, role, key)

    assert ops(Role.WATCH, alive_pattern())
    for topic in (Topic.MOTION_STATE, Topic.GRASP_PLAN, Topic.GRASP_MODEL):
        assert ops(Role.SUBSCRIBE, every_gantry(topic)), topic
    assert ops(Role.QUERY, "leafgrasp/*/*/http")
    assert ops(Role.QUERY, http_key(None, "trainer")) and ops(Role.QUERY, http_key("g7", "motion"))
    assert ops(Role.PUBLISH, key_for("g3", Topic.MOTION_ESTOP)) and ops(Role.PUBLISH, every_gantry(Topic.MOTION_ESTOP))
    assert ops(Role.SERVE, http_key(None, "ops"))
    # Nothing a gantry's services alone may do.
    assert not ops(Role.SERVE, key_for("g1", Topic.GRASP_PLAN_REQUEST))
    assert not ops(Role.PUBLISH, key_for("g1", Topic.MOTION_OUTCOME))
    assert not ops(Role.PUBLISH, site_key(SiteTopic.MODELS_GRASPCNN))
    assert not ops(Role.TOKEN, alive_key("g1", "motion"))
    assert not ops(Role.SERVE, http_key("g1", "motion"))


def test_each_service_serves_its_own_http_address_and_no_one_elses() -> None:
    everyone = [*EVERYONE, ("ops", None)]
    addresses = [(http_key("g1", s), s) for s in GANTRY_SERVICES] + [(http_key(None, s), s) for s in ("trainer", "ops")]
    for key, owner in addresses:
        servers = [s for s, g in everyone if permits(s, g, Role.SERVE, key)]
        assert servers == [owner], (key, servers)
    assert not permits("grasp", "g1", Role.SERVE, http_key("g2", "grasp"))


@pytest.mark.parametrize("user", ["mallory", "grasp", "grasp@", "grasp@site", "sim@g1", "grasp@g/1", "trainer@g1"])
def test_user_names_outside_the_scheme_are_refused(user: str) -> None:
    with pytest.raises(ValueError):
        parse_user(user)


def test_credentials_files_are_private_and_rotate(tmp_path: Path) -> None:
    first = generate_credentials(tmp_path / "z", ["g1", "g2"])
    assert set(first) == {f"{s}@{g}" for s in GANTRY_SERVICES for g in ("g1", "g2")} | {"trainer", "operator", "ops"}
    assert stat.S_IMODE((tmp_path / "z").stat().st_mode) == 0o700
    for user, creds in first.items():
        path = credentials_path(tmp_path / "z", user)
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert load_credentials(path) == creds and creds.password not in repr(creds)
    assert read_dictionary(tmp_path / "z" / ROUTER_DICTIONARY) == {u: c.password for u, c in first.items()}
    second = generate_credentials(tmp_path / "z", ["g1", "g2"])
    assert all(second[u].password != first[u].password for u in first)
    os.chmod(credentials_path(tmp_path / "z", "trainer"), 0o644)
    with pytest.raises(ValueError, match="readable by group or others"):
        load_credentials(credentials_path(tmp_path / "z", "trainer"))


def test_every_zenoh_session_of_the_stack_authenticates(tmp_path: Path) -> None:
    layout = StackLayout(tmp_path, gantries=2)
    specs = {s.name: s for s in stack_specs(layout)}
    router = specs.pop("router").argv
    assert router[router.index("--auth-dir") + 1] == str(layout.zenoh_dir)
    assert router[router.index("--listen") + 1].startswith("tcp/127.0.0.1:")
    for name, spec in specs.items():
        if name.endswith("-sim"):
            assert "LEAFGRASP_ZENOH_CREDENTIALS" not in spec.env  # the sim is not on Zenoh
            continue
        gantry, _, service = name.partition("-")
        user = user_for(name) if name in ("trainer", "ops") else user_for(service, gantry)
        assert spec.env["LEAFGRASP_ZENOH_CREDENTIALS"] == str(credentials_path(layout.zenoh_dir, user)), name


def test_outside_development_a_service_needs_zenoh_credentials(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="zenoh_credentials is required"):
        ServiceSettings(environment="production").zenoh_auth()
    assert ServiceSettings(environment="production", zenoh_connect="").zenoh_auth() is None
    assert ServiceSettings().zenoh_auth() is None  # development: an open router is fine
    creds = generate_credentials(tmp_path, ["g1"])
    s = ServiceSettings(environment="production", zenoh_credentials=credentials_path(tmp_path, "grasp@g1"))
    assert s.zenoh_auth() == creds["grasp@g1"]


def test_the_ros2_bridge_publishes_on_the_ros_side_only_and_e_stops_like_the_operator(tmp_path: Path) -> None:
    assert permits("ros2_bridge", "g1", Role.PUBLISH, "42/g1/camera/left/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_x")
    assert permits("ros2_bridge", "g1", Role.PUBLISH, "0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_x")
    assert permits("ros2_bridge", "g1", Role.SUBSCRIBE, "232/g1/estop/std_msgs::msg::dds_::Empty_/RIHS01_x")
    assert permits("ros2_bridge", "g1", Role.TOKEN, "@ros2_lv/42/zid/0/0/NN/%/%g1/leafgrasp_bridge")
    assert permits("ros2_bridge", "g1", Role.PUBLISH, key_for("g1", Topic.MOTION_ESTOP))
    assert permits("ros2_bridge", "g1", Role.SUBSCRIBE, key_for("g1", Topic.GRASP_PLAN))
    # Nothing of LeafGrasp's own beyond that, and no other gantry's ROS topics.
    for topic in (Topic.GRASP_PLAN, Topic.MOTION_OUTCOME, Topic.PERCEPTION_SCENE):
        assert not permits("ros2_bridge", "g1", Role.PUBLISH, key_for("g1", topic))
    assert not permits("ros2_bridge", "g1", Role.SERVE, key_for("g1", Topic.GRASP_PLAN_REQUEST))
    assert not permits("ros2_bridge", "g1", Role.PUBLISH, "42/g2/camera/left/image_raw/x/y")
    assert not permits("ros2_bridge", "g1", Role.PUBLISH, "leafgrasp/g1/tf/x")
    acl = acl_config(["ros2_bridge@g1", "motion@g1"])
    assert {s["id"] for s in acl["subjects"]} == {"ros2_bridge@g1", "motion@g1"}
    # `up --ros2-domain` gives each bridge its own credentials.
    layout = StackLayout(tmp_path, gantries=1, ros2_domain=42)
    bridge = next(s for s in stack_specs(layout) if s.name == "g1-ros2_bridge")
    assert bridge.env["LEAFGRASP_ZENOH_CREDENTIALS"] == str(credentials_path(layout.zenoh_dir, "ros2_bridge@g1"))
    creds = generate_credentials(layout.zenoh_dir, ["g1"], ros2_bridges=True)
    assert "ros2_bridge@g1" in creds and "ros2_bridge@g1" in read_dictionary(layout.zenoh_dir / ROUTER_DICTIONARY)


def test_ros2_tools_connect_as_the_operator_see_every_topic_and_may_e_stop() -> None:
    assert permits("operator", None, Role.SUBSCRIBE, "42/g1/camera/left/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_x")
    assert permits("operator", None, Role.PUBLISH, "42/g1/estop/std_msgs::msg::dds_::Empty_/RIHS01_x")
    assert not permits("operator", None, Role.PUBLISH, "42/g1/grasp/pose/x/y")
    assert not permits("ops", None, Role.SUBSCRIBE, "42/g1/camera/left/image_raw/x/y")
