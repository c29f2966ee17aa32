"""docker-compose.yml and `leafgrasp up` describe the same deployment: services, commands, environment;
and the compose file keeps Zenoh locked down (router version, credentials, keys, published port)."""

import json
import stat
from importlib.metadata import version
from pathlib import Path

import yaml
import zenoh

from services.site.stack import StackLayout, stack_specs
from services.site.up import provision_site
from shared.zenoh_io.access import CREDENTIALS_FILENAME, GANTRY_SERVICES, ROUTER_DICTIONARY, user_for

ROOT = Path(__file__).resolve().parents[2]
# Keys only a container deployment needs: binding inside the compose network and its token.
DEPLOYMENT_ONLY = {"LEAFGRASP_API_TOKEN", "LEAFGRASP_TRAINER_DATABASE_URL"}
# Values that name addresses or paths: they differ between 127.0.0.1/runs/ and the compose network.
LOCATION_KEYS = {"LEAFGRASP_ZENOH_CONNECT", "LEAFGRASP_DATA_DIR", "LEAFGRASP_ENVIRONMENT",
                 "LEAFGRASP_PERCEPTION_SIM_URL", "LEAFGRASP_SIM_GANTRY_LINK",
                 "LEAFGRASP_SIM_GRIPPER_LINK", "LEAFGRASP_MOTION_GANTRY_PORT", "LEAFGRASP_MOTION_GRIPPER_PORT",
                 "LEAFGRASP_GRASP_PUBLIC_KEY", "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH", "LEAFGRASP_TRAINER_DATA_DIR",
                 "LEAFGRASP_ZENOH_CREDENTIALS"}
# Compose-only: infrastructure (`leafgrasp up` keeps the site dataset in SQLite) and the one-shot
# container that provisions credentials and keys (`ensure_keys` locally).
COMPOSE_ONLY = {"postgres", "provision"}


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
            # Compose uses the official router image with the provisioned config; locally
            # zenoh-python runs in router mode with the same credentials and access control.
            assert compose[name]["command"] == ["-c", "/zenoh/router.json5"]
            assert "--auth-dir" in spec.argv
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


def _mounts(service: dict) -> list[dict]:
    out = []
    for v in service.get("volumes", []):
        if isinstance(v, str):
            source, target, *mode = v.split(":")
            out.append({"source": source, "target": target, "read_only": mode == ["ro"]})
        else:
            out.append(v)
    return out


def test_the_router_image_is_the_clients_zenoh_version():
    assert _compose()["router"]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"


def test_the_router_port_is_published_on_loopback_unless_configured():
    (port,) = _compose()["router"]["ports"]
    assert port == "${LEAFGRASP_ZENOH_PUBLISH:-127.0.0.1}:7447:7447"


def test_each_zenoh_service_mounts_its_own_credentials_only():
    compose = _compose()
    users = {name: user_for(name, "g1") for name in GANTRY_SERVICES} | {s: user_for(s) for s in ("trainer", "ops")}
    for name, user in users.items():
        service = compose[name]
        zenoh_mounts = [m for m in _mounts(service) if m["source"] == "zenoh-auth"]
        assert len(zenoh_mounts) == 1 and zenoh_mounts[0]["read_only"], name
        assert zenoh_mounts[0]["volume"]["subpath"] == user, name
        assert service["environment"]["LEAFGRASP_ZENOH_CREDENTIALS"] == f"{zenoh_mounts[0]['target']}/{CREDENTIALS_FILENAME}"
    router = [m for m in _mounts(compose["router"]) if m["source"] == "zenoh-auth"]
    assert router == [{"type": "volume", "source": "zenoh-auth", "target": "/zenoh", "read_only": True,
                       "volume": {"subpath": "router"}}]
    assert all(m["source"] != "zenoh-auth" for m in _mounts(compose["sim"]))


def test_only_the_public_key_reaches_the_gantry_containers():
    compose = _compose()
    for name, service in compose.items():
        sources = {m["source"] for m in _mounts(service)}
        if "trainer-keys" in sources:
            assert name in ("trainer", "provision"), name
    grasp = {m["source"]: m for m in _mounts(compose["grasp"])}
    assert grasp["public-keys"]["read_only"] and "trainer-keys" not in grasp


def test_provision_writes_what_the_router_and_services_read(tmp_path: Path):
    compose = _compose()
    argv = compose["provision"]["command"]
    assert argv[:2] == ["leafgrasp", "provision"]
    opts = dict(zip(argv[2::2], argv[3::2], strict=False))
    assert opts["--gantries"] == "g1"
    # Provision sees the zenoh-auth volume at --zenoh-dir; the router the "router" folder at /zenoh.
    zenoh_dir = opts["--zenoh-dir"]
    assert opts["--router-config"] == f"{zenoh_dir}/router/router.json5"
    assert opts["--router-dictionary-path"] == "/zenoh/" + ROUTER_DICTIONARY.removeprefix("router/")
    # Run it for real into a scratch tree and check the files and their modes.
    root = tmp_path / "zenoh"
    provision_site(zenoh_dir=root, gantry_ids=["g1"], private_key_dir=tmp_path / "trainer-keys",
                   public_key_dir=tmp_path / "public-keys", router_listen=opts["--router-listen"],
                   router_config=root / "router" / "router.json5",
                   router_dictionary_path=opts["--router-dictionary-path"])
    config_text = (root / "router" / "router.json5").read_text()
    zenoh.Config.from_json5(config_text)  # zenoh itself accepts it
    config = json.loads(config_text)
    assert config["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/zenoh/usrpwd.txt"
    assert config["access_control"]["default_permission"] == "deny"
    assert config["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    for user in ("perception@g1", "grasp@g1", "motion@g1", "trainer", "operator", "ops"):
        path = root / user / CREDENTIALS_FILENAME
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, user
    assert stat.S_IMODE((root / ROUTER_DICTIONARY).stat().st_mode) == 0o600
    assert [p.name for p in (tmp_path / "public-keys").iterdir()] == ["release_signing_key.pub.pem"]
