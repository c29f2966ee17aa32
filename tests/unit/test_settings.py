"""ServiceSettings: the LEAFGRASP_ prefix, per-service prefixes, and refusal of unsafe tokens."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError
from pydantic_settings import SettingsConfigDict

from shared.settings import ServiceSettings

STRONG = "x" * 16


class GraspLikeSettings(ServiceSettings):
    """A service subclass as config.py files write them."""

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_GRASP_")

    http_port: int = 8102
    model_dir: Path = Path("models")


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[pytest.MonkeyPatch]:
    import os

    for name in list(os.environ):
        if name.upper().startswith("LEAFGRASP_"):
            monkeypatch.delenv(name)
    yield monkeypatch


def test_defaults_work_locally() -> None:
    s = ServiceSettings()
    assert s.gantry_id == "g1"
    assert s.zenoh_connect == "tcp/127.0.0.1:7447"
    assert s.http_host == "127.0.0.1"
    assert s.api_token is None
    assert s.environment == "development"
    assert s.log_json is False
    assert s.threads == 1
    assert s.data_dir == Path("data")


def test_env_prefix(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("LEAFGRASP_GANTRY_ID", "g7")
    clean_env.setenv("LEAFGRASP_LOG_JSON", "1")
    clean_env.setenv("LEAFGRASP_THREADS", "2")
    clean_env.setenv("LEAFGRASP_DATA_DIR", "/tmp/lg")
    clean_env.setenv("LEAFGRASP_LOG_LEVEL", "debug")
    clean_env.setenv("GANTRY_ID", "unprefixed-is-ignored")
    s = ServiceSettings()
    assert (s.gantry_id, s.log_json, s.threads, s.data_dir, s.log_level) == (
        "g7",
        True,
        2,
        Path("/tmp/lg"),
        "DEBUG",
    )


def test_service_prefix_over_shared_prefix(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("LEAFGRASP_GANTRY_ID", "g2")
    clean_env.setenv("LEAFGRASP_THREADS", "1")
    clean_env.setenv("LEAFGRASP_GRASP_THREADS", "2")
    clean_env.setenv("LEAFGRASP_GRASP_MODEL_DIR", "/m")
    # A service field is read under the service prefix only (no cross-talk between services).
    clean_env.setenv("LEAFGRASP_MODEL_DIR", "/wrong")
    s = GraspLikeSettings()
    assert s.gantry_id == "g2"
    assert s.threads == 2
    assert s.model_dir == Path("/m")
    assert s.http_port == 8102
    assert ServiceSettings().threads == 1
    assert GraspLikeSettings(threads=3).threads == 3  # arguments win over the environment


@pytest.mark.parametrize("token", ["changeme", "CHANGEME", "short-token", "x" * 15])
@pytest.mark.parametrize("environment", ["production", "test"])
def test_unsafe_token_refused_outside_development(
    clean_env: pytest.MonkeyPatch, token: str, environment: str
) -> None:
    clean_env.setenv("LEAFGRASP_ENVIRONMENT", environment)
    clean_env.setenv("LEAFGRASP_API_TOKEN", token)
    with pytest.raises(ValidationError, match="api_token"):
        ServiceSettings()


def test_weak_token_accepted_in_development_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="shared.settings"):
        s = ServiceSettings(api_token=SecretStr("changeme"))
    assert s.api_token is not None and s.api_token.get_secret_value() == "changeme"
    assert "weak" in caplog.text


def test_strong_token_accepted_and_hidden(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("LEAFGRASP_ENVIRONMENT", "production")
    clean_env.setenv("LEAFGRASP_API_TOKEN", STRONG)
    s = ServiceSettings()
    assert s.api_token is not None and s.api_token.get_secret_value() == STRONG
    assert STRONG not in repr(s)


def test_token_required_when_exposed_outside_development() -> None:
    with pytest.raises(ValidationError, match="required"):
        ServiceSettings(environment="production", http_host="0.0.0.0")
    assert ServiceSettings(
        environment="production", http_host="0.0.0.0", api_token=SecretStr(STRONG)
    ).api_token
    assert ServiceSettings(environment="production", http_host="::1").api_token is None
    assert ServiceSettings(environment="development", http_host="0.0.0.0").api_token is None


def test_empty_token_means_none(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("LEAFGRASP_API_TOKEN", "")
    assert ServiceSettings(environment="production").api_token is None


@pytest.mark.parametrize("gantry_id", ["g/1", "g*", "site", "", "a b", "x" * 65])
def test_gantry_id_must_be_a_key_chunk(gantry_id: str) -> None:
    with pytest.raises(ValidationError, match="gantry_id"):
        ServiceSettings(gantry_id=gantry_id)


@pytest.mark.parametrize("field,value", [("threads", 0), ("http_port", 70000), ("environment", "prod")])
def test_out_of_range_values_refused(field: str, value: object) -> None:
    with pytest.raises(ValidationError, match=field):
        ServiceSettings(**{field: value})  # type: ignore[arg-type]
