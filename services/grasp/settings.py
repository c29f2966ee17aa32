"""Settings of the grasp service (pydantic-settings; `config.py` holds the planner's GraspConfig)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.settings import ServiceSettings

__all__ = ["GraspSettings", "DEFAULT_MODEL_DIR"]

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "default_model"  # the model shipped in the package


class GraspSettings(ServiceSettings):
    """The grasp service's settings, from the environment.

    Shared (``LEAFGRASP_GRASP_<NAME>`` first, else ``LEAFGRASP_<NAME>``): ``GANTRY_ID``,
    ``ZENOH_CONNECT``, ``HTTP_HOST``, ``HTTP_PORT`` (default 8102), ``API_TOKEN``,
    ``ENVIRONMENT``, ``LOG_JSON``, ``LOG_LEVEL``, ``THREADS``, ``DATA_DIR``.

    Own (``LEAFGRASP_GRASP_<NAME>``):

    - ``MODEL_DIR``: the model folder served at start-up (default: the shipped default model);
    - ``PUBLIC_KEY``: the site's Ed25519 public key (PEM); without it every release is refused;
    - ``MODE``: the planner mode at start-up (hybrid, geometric, neural, static);
    - ``SAMPLE_DB``: the sample log file (default ``<DATA_DIR>/grasp/samples.sqlite3``);
    - ``SAMPLE_RETENTION_S``: how long acknowledged samples are kept (default 7 days);
    - ``PENDING_RETENTION_S``: how long candidates wait for a usable outcome (default 1 day);
    - ``PRUNE_INTERVAL_S``: how often the log is pruned (default 300 s);
    - ``SAMPLES_MAX_LIMIT``: the most samples one ``…/grasp/samples`` reply carries (default 256);
    - ``PLAN_REQUEST_WAIT_S``: the least a plan request waits for its cycle's scene (default 2 s; learned above it: 3 × p95 of recent waits, 5 × it before any, at most 30 s);
    - ``FETCH_LATEST_RELEASE``: ask ``leafgrasp/site/models/graspcnn/latest`` at start-up (default true);
    - ``LATEST_RELEASE_TIMEOUT_S``: how long that query waits (default 3 s);
    - ``EXPLORE_POLICY``: ``off`` (default) or ``epsilon``: whether this site's plans sometimes execute
      a non-greedy candidate among the validated top ``EXPLORE_TOP_K`` (default 3), with probability
      ``EXPLORE_EPSILON`` (default 0.1), at most ``EXPLORE_BUDGET_SHARE`` (default 0.1) of the last
      ``EXPLORE_BUDGET_WINDOW`` (default 200) plans (services/grasp/exploration.py).
    """

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_GRASP_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8102, ge=0, le=65535)
    model_dir: Path = DEFAULT_MODEL_DIR
    public_key: Path | None = None
    mode: Literal["hybrid", "geometric", "neural", "static"] = "hybrid"
    sample_db: Path | None = None
    sample_retention_s: float = Field(default=7 * 24 * 3600.0, ge=0)
    pending_retention_s: float = Field(default=24 * 3600.0, ge=0)
    prune_interval_s: float = Field(default=300.0, gt=0)
    samples_max_limit: int = Field(default=256, ge=1, le=4096)
    plan_request_wait_s: float = Field(default=2.0, gt=0, le=60, description="least wait for a plan request's scene; learned above it")
    fetch_latest_release: bool = True
    latest_release_timeout_s: float = Field(default=3.0, gt=0, le=60)
    explore_policy: Literal["off", "epsilon"] = "off"
    explore_epsilon: float = Field(default=0.1, ge=0, le=1)
    explore_top_k: int = Field(default=3, ge=1, le=20)
    explore_budget_share: float = Field(default=0.1, ge=0, le=1)
    explore_budget_window: int = Field(default=200, ge=1)

    @property
    def sample_db_path(self) -> Path:
        return self.sample_db if self.sample_db is not None else self.data_dir / "grasp" / "samples.sqlite3"

    @property
    def model_state_dir(self) -> Path:
        """The served release and the highest release sequence seen, restored at start."""
        return self.data_dir / "grasp" / "model"

    @property
    def model_workdir(self) -> Path:
        """Where releases are unpacked for loading (emptied right after)."""
        return self.data_dir / "grasp" / "incoming"
