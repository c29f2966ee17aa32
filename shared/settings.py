"""Configuration every LeafGrasp service shares, read from ``LEAFGRASP_*`` environment variables.

Each service subclasses `ServiceSettings` in its ``config.py`` and gives itself a service prefix;
its own fields are then read from ``LEAFGRASP_<SERVICE>_<FIELD>``, and every shared field from
``LEAFGRASP_<SERVICE>_<FIELD>`` first, else ``LEAFGRASP_<FIELD>``::

    class GraspSettings(ServiceSettings):
        model_config = SettingsConfigDict(env_prefix="LEAFGRASP_GRASP_")

        http_port: int = 8102                 # LEAFGRASP_GRASP_HTTP_PORT (a service default)
        model_dir: Path = Path("models")      # LEAFGRASP_GRASP_MODEL_DIR

    # LEAFGRASP_GANTRY_ID=g2 LEAFGRASP_THREADS=1 LEAFGRASP_GRASP_THREADS=2
    GraspSettings()   # gantry_id "g2", threads 2 (the service's own setting wins)

Build settings in the app factory or lifespan, never at import time. Outside
``environment="development"`` an API token must be a real secret (not "changeme", at least 16
characters), and a service bound to a non-loopback address must have one; otherwise
construction fails with pydantic's ``ValidationError`` naming the field.
"""

from __future__ import annotations

import ipaddress
import logging
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from shared.zenoh_io.access import ZenohCredentials, load_credentials

__all__ = ["ENV_PREFIX", "MIN_TOKEN_LENGTH", "ServiceSettings"]

log = logging.getLogger(__name__)

ENV_PREFIX = "LEAFGRASP_"
MIN_TOKEN_LENGTH = 16
_UNSAFE_TOKENS = frozenset({"changeme", "change-me", "secret", "password", "token"})
# A gantry id becomes one Zenoh key chunk: no '/', wildcards or other key-expression syntax;
# "site" is the site-wide namespace (leafgrasp/site/...).
_GANTRY_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class _SharedEnvSource(EnvSettingsSource):
    """``LEAFGRASP_<FIELD>`` for the fields every service shares, below the service's own prefix."""

    def __call__(self) -> dict[str, Any]:
        shared = ServiceSettings.model_fields
        return {k: v for k, v in super().__call__().items() if k in shared}


class ServiceSettings(BaseSettings):
    """The settings every service has; subclass per service with its own ``env_prefix``."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", validate_default=True)

    gantry_id: str = "g1"
    zenoh_connect: str = "tcp/127.0.0.1:7447"
    # A 0600 JSON file {"user", "password"} (`shared.zenoh_io.access`); required outside
    # development: the site's router refuses sessions without credentials.
    zenoh_credentials: Path | None = None
    http_host: str = "127.0.0.1"
    http_port: int = Field(default=8100, ge=0, le=65535)
    # What other machines should call (compose: http://motion:8103); derived from host/port if unset.
    http_advertise_url: str | None = None
    api_token: SecretStr | None = None
    environment: Literal["development", "test", "production"] = "development"
    log_json: bool = False
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    threads: int = Field(default=1, ge=1, le=64, description="thread budget of this process")
    data_dir: Path = Path("data")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Earlier sources win: arguments, then the service's prefix, then the shared prefix.
        shared = _SharedEnvSource(settings_cls, env_prefix=ENV_PREFIX)
        return (init_settings, env_settings, shared, dotenv_settings, file_secret_settings)

    def advertised_http_url(self) -> str | None:
        """The base URL this service tells Zenoh peers about; None when it has no fixed port."""
        if self.http_advertise_url:
            return self.http_advertise_url.rstrip("/")
        if self.http_port == 0:
            return None  # the kernel picks the port (tests): nothing stable to advertise
        host = "127.0.0.1" if self.http_host in ("0.0.0.0", "::", "") else self.http_host
        return f"http://{host}:{self.http_port}"

    @field_validator("gantry_id")
    @classmethod
    def _check_gantry_id(cls, value: str) -> str:
        if not _GANTRY_ID_RE.match(value) or value == "site":
            raise ValueError(
                "gantry_id must be 1-64 letters, digits, '_' or '-' and not 'site' "
                f"(it is a Zenoh key chunk), got {value!r}"
            )
        return value

    @field_validator("api_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value: object) -> object:
        # LEAFGRASP_API_TOKEN= (set but empty) means "no token", not "the empty token".
        return None if value == "" else value

    @field_validator("zenoh_credentials", mode="before")
    @classmethod
    def _empty_path_is_none(cls, value: object) -> object:
        return None if value == "" else value

    def zenoh_auth(self) -> ZenohCredentials | None:
        """The credentials a service's Zenoh session presents (called by the services that use Zenoh).

        None in development without a file; outside development a missing file is a ValueError
        (the site's router admits only authenticated sessions), and so is one readable by others.
        """
        if self.zenoh_credentials is None:
            if self.environment != "development" and self.zenoh_connect.strip():
                raise ValueError(
                    f"zenoh_credentials is required when environment is {self.environment!r} "
                    "(LEAFGRASP_ZENOH_CREDENTIALS: the service's 0600 credentials file)"
                )
            return None
        return load_credentials(self.zenoh_credentials)

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_level(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _check_token(self) -> ServiceSettings:
        token = self.api_token.get_secret_value() if self.api_token is not None else None
        weak = token is not None and (token.lower() in _UNSAFE_TOKENS or len(token) < MIN_TOKEN_LENGTH)
        if self.environment == "development":
            if weak:
                log.warning("api_token is weak; accepted only because environment is development")
            return self
        if weak:
            raise ValueError(
                f"api_token must not be a placeholder and must have at least {MIN_TOKEN_LENGTH} "
                f"characters when environment is {self.environment!r}"
            )
        if token is None and not _is_loopback(self.http_host):
            raise ValueError(
                f"api_token is required when http_host is {self.http_host!r} (not loopback) "
                f"and environment is {self.environment!r}"
            )
        return self


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
