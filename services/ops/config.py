"""Ops service configuration (``LEAFGRASP_OPS_*``; shared fields also from ``LEAFGRASP_*``)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.settings import ServiceSettings

__all__ = ["OpsSettings"]


class OpsSettings(ServiceSettings):
    """The ops service needs no list of gantries: it finds them by liveliness."""

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_OPS_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8100, ge=0, le=65535)
    success_window_cycles: int = Field(20, ge=1, le=10_000, description="N of 'success rate over the last N cycles'")
    history_cycles: int = Field(500, ge=10, le=100_000, description="cycles kept per gantry for the history chart")
    upstream_timeout_s: float = Field(3.0, gt=0, description="one HTTP call to a gantry's service")
    estop_timeout_s: float = Field(1.0, gt=0, description="waiting for a motion service to confirm an e-stop")
    event_ring: int = Field(5000, ge=100, le=1_000_000, description="merged events kept for Last-Event-ID replay")
    sse_max_stream_s: float | None = Field(
        None, gt=0, description="end each event stream after this long (the browser resumes by Last-Event-ID); "
        "for proxies that cut long responses, and for testing resumption")
    jobs_per_gantry: int = Field(500, ge=1, le=500, description="recent jobs asked of each motion for /v1/jobs")
