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
# Compose-only: infrastructure (`leafgrasp up` keeps the site dataset and registry in SQLite and
# files), the second trainer standing by on it, and the one-shot container that provisions
# credentials and keys (`ensure_keys` locally).
COMPOSE_ONLY = {"postgres", "provision", "trainer-standby"}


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
        assert ("[trainer]" in dockerfile) == (name in ("trainer", "trainer-standby")), name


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
    users["trainer-standby"] = user_for("trainer")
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
            assert name in ("trainer", "trainer-standby", "provision"), name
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


def test_the_standby_trainer_shares_the_registry_through_postgres_only():
    """The second trainer is the first one's twin on the same database: same image, command and
    environment (but where it says it answers), its own data volume: the registry reaches it
    through PostgreSQL, not a shared folder (a standby on another host has none)."""
    from services.trainer.settings import TrainerSettings

    compose = _compose()
    trainer, standby, postgres = compose["trainer"], compose["trainer-standby"], compose["postgres"]
    assert standby["build"] == trainer["build"] and standby["command"] == trainer["command"]
    differs = {k for k in set(trainer["environment"]) | set(standby["environment"])
               if trainer["environment"].get(k) != standby["environment"].get(k)}
    assert differs == {"LEAFGRASP_TRAINER_HTTP_ADVERTISE_URL"}
    assert standby["environment"]["LEAFGRASP_TRAINER_HTTP_ADVERTISE_URL"] == "http://trainer-standby:8104"
    # The URL names the postgres service, its user and database; both wait for it to be healthy.
    url = trainer["environment"]["LEAFGRASP_TRAINER_DATABASE_URL"]
    pg = postgres["environment"]
    assert url.startswith(f"postgresql+psycopg://{pg['POSTGRES_USER']}:")
    assert url.endswith(f"@postgres:5432/{pg['POSTGRES_DB']}")
    assert pg["POSTGRES_PASSWORD"] in url
    for service in (trainer, standby):
        assert service["depends_on"]["postgres"] == {"condition": "service_healthy"}
    # With that URL the trainer keeps its registry in the database (the setting's own rule).
    env = {k: v for k, v in standby["environment"].items() if k.startswith("LEAFGRASP_TRAINER_")}
    settings = TrainerSettings.model_validate({k.removeprefix("LEAFGRASP_TRAINER_").lower(): v for k, v in env.items()})
    assert settings.registry_in_database
    # No data volume in common: only the read-only key and each one's Zenoh credentials.
    mounts = {m["source"]: m for m in _mounts(standby)}
    shared = set(mounts) & {m["source"] for m in _mounts(trainer)}
    assert shared == {"trainer-keys", "zenoh-auth"}, shared
    assert mounts["trainer-keys"]["read_only"]
    data = next(m for m in _mounts(standby) if m["target"] == "/data")
    assert data["source"] == "trainer-standby-data" and data["source"] in yaml.safe_load(
        (ROOT / "docker-compose.yml").read_text())["volumes"]
    assert standby["ports"] != trainer["ports"]
