"""docker-compose.yml and `leafgrasp up` describe the same deployment: services, commands, environment."""

from pathlib import Path

import yaml

from services.site.stack import StackLayout, stack_specs

ROOT = Path(__file__).resolve().parents[2]
# Keys only a container deployment needs: binding inside the compose network and its token.
DEPLOYMENT_ONLY = {"LEAFGRASP_API_TOKEN", "LEAFGRASP_TRAINER_DATABASE_URL"}
# Infrastructure only compose runs (`leafgrasp up` keeps the site dataset in SQLite).
COMPOSE_ONLY = {"postgres"}
# Values that name addresses or paths: they differ between 127.0.0.1/runs/ and the compose network.
LOCATION_KEYS = {"LEAFGRASP_ZENOH_CONNECT", "LEAFGRASP_DATA_DIR", "LEAFGRASP_ENVIRONMENT",
                 "LEAFGRASP_PERCEPTION_SIM_URL", "LEAFGRASP_SIM_GANTRY_LINK",
                 "LEAFGRASP_SIM_GRIPPER_LINK", "LEAFGRASP_MOTION_GANTRY_PORT", "LEAFGRASP_MOTION_GRIPPER_PORT",
                 "LEAFGRASP_GRASP_PUBLIC_KEY", "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH", "LEAFGRASP_TRAINER_DATA_DIR"}


def _compose():
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def test_same_services():
    specs = {s.name.removeprefix("g1-") for s in stack_specs(StackLayout(Path("/tmp/x")))}
    assert specs == set(_compose()) - COMPOSE_ONLY


def test_same_commands_and_environment():
    compose = _compose()
    for spec in stack_specs(StackLayout(Path("/tmp/x"))):
        name = spec.name.removeprefix("g1-")
        if name == "router":
            # Compose uses the official router image; locally zenoh-python runs in router mode.
            assert compose[name]["image"].startswith("eclipse/zenoh")
            assert "tcp/0.0.0.0:7447" in compose[name]["command"]
            continue
        service = compose[name]
        assert tuple(service["command"][1:]) == spec.argv[1:], name
        env = {k: str(v) for k, v in service["environment"].items()}
        env = {k: v for k, v in env.items() if k not in DEPLOYMENT_ONLY and not k.endswith(("_HTTP_HOST", "_HTTP_ADVERTISE_URL"))}
        assert set(env) == set(spec.env), (name, set(env) ^ set(spec.env))
        for key, value in spec.env.items():
            if key not in LOCATION_KEYS:
                assert env[key] == value, (name, key)
        assert "/readyz" in " ".join(service["healthcheck"]["test"]), name


def test_torch_only_in_the_trainer_image():
    compose = _compose()
    for name, service in compose.items():
        if "build" not in service:
            continue
        dockerfile = (ROOT / service["build"]["dockerfile"]).read_text()
        assert ("[trainer]" in dockerfile) == (name == "trainer"), name
