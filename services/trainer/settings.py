"""The trainer service's settings, read from ``LEAFGRASP_TRAINER_*`` (shared fields also ``LEAFGRASP_*``).

Environment variables (``LEAFGRASP_TRAINER_<FIELD>``; the shared ones fall back to ``LEAFGRASP_<FIELD>``):

Shared (`ServiceSettings`): ``ZENOH_CONNECT`` (default ``tcp/127.0.0.1:7447``), ``HTTP_HOST``
(127.0.0.1), ``HTTP_PORT`` (8104 here), ``API_TOKEN`` (bearer token of the mutating routes),
``ENVIRONMENT`` (development|test|production), ``LOG_JSON``, ``LOG_LEVEL``, ``THREADS`` (the torch /
onnxruntime / OpenCV thread budget, default 1), ``DATA_DIR`` (default ``data/trainer``).

Trainer:
- ``REGISTRY_DIR``: model registry root (default ``<data_dir>/registry``; models in ``graspcnn/<N>/``);
  with the registry in the database, the local folder for staging and verified copies of versions.
- ``REGISTRY_STORE`` (auto|files|database): where the registry (versions with their ONNX bytes,
  aliases, champion changes, gate decisions, the release sequence) lives; auto: in the site's
  database when ``DATABASE_URL`` is set or the dataset is on PostgreSQL (trainers on several
  hosts share it), else files under ``REGISTRY_DIR``.
- ``DATASET_URL``: SQLAlchemy URL of the site dataset (default ``sqlite:///<data_dir>/dataset.db``;
  ``postgresql+psycopg://user:pw@host/db`` selects PostgreSQL, which needs the psycopg package).
- ``PRIVATE_KEY_PATH``: the site's Ed25519 release key, PEM (default
  ``<data_dir>/keys/release_signing_key.pem``); generated on first start only in development.
- ``DEFAULT_MODEL_DIR``: the model that seeds an empty registry as version 1 champion (default:
  the shipped ``services/grasp/default_model``).
- ``RETRAIN_EVERY_N`` (64): retrain after this many new labelled samples (0: only on request).
- ``PULL_INTERVAL_S`` (5), ``PULL_PAGE_SIZE`` (128), ``PULL_TIMEOUT_S`` (10), ``PULL_BACKOFF_MAX_S`` (30).
- ``TEACHER_FIRST_SEED`` (1000), ``TEACHER_SCENES`` (150): the teacher data set trained on
  (built once and cached in the data dir; the default model's recipe), or ``TEACHER_DATASET_PATH``
  (an existing .npz PatchDataset to use instead).
- ``FROZEN_VAL_FIRST_SEED`` (1900), ``FROZEN_VAL_SCENES`` (40): the gate's frozen validation set.
- ``BENCHMARK_FIRST_SEED`` (1950), ``BENCHMARK_SCENES`` (20): the gate's benchmark slice.
- ``OUTCOME_HOLDOUT_FRACTION`` (0.2): share of outcome plants held out for the gate's off-policy
  estimate, never trained on.
- ``PHYSICS_GATE_FIRST_SEED`` (32000), ``PHYSICS_GATE_PLANTS`` (20), ``PHYSICS_GATE_SCALE`` (0.5): the
  release gate's frozen simulated set (compound and crowded plants in turn, rendered at that scale,
  judged by the grasp physics; the learning benchmark's gate set, bench/seeds.py), cached in
  ``<data_dir>/gate/physics``; 0 plants: no frozen test. ``GATE_FROZEN_TOLERANCE`` (0): how many
  fewer frozen plants the challenger may sample than the champion.
- ``GATE_LEAF_VETO`` (the grasp service's default ``GraspConfig.cnn_leaf_veto``, 0: off): the leaf veto the gate
  replays the models with.
- ``GATE_VAL_TOLERANCE`` (0.02), ``GATE_BENCH_TOLERANCE`` (0.05): the teacher-set gate's
  (`services.trainer.gate`, no longer what a job releases by).
- ``TRAIN_MAX_EPOCHS`` (200), ``TRAIN_PATIENCE`` (15), ``TRAIN_MAX_WALL_TIME_S`` (none),
  ``TRAIN_AUGMENT_COPIES`` (3), ``TRAIN_SEED`` (0): the training recipe's knobs (tests cap them).
- ``PUBLISH_ON_START`` (true): publish the champion's release once at start, for gantries that
  came up before the trainer.
- ``REPUBLISH_ON_DISCOVERY`` (true): publish the champion again when a grasp service (re)appears
  (a gantry started, or all reconnected after a router restart: a release put during the outage
  was lost); serving the same version again is a no-op on the gantry.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

import services.grasp
from services.grasp.config import GraspConfig
from services.trainer.gate import GateConfig, SeedRange
from shared.settings import ServiceSettings
from shared.signing import PRIVATE_KEY_FILENAME

__all__ = ["DEFAULT_MODEL_DIR", "TrainerSettings"]

DEFAULT_MODEL_DIR = Path(services.grasp.__file__).resolve().parent / "default_model"


class TrainerSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_TRAINER_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8104, ge=0, le=65535)
    data_dir: Path = Path("data/trainer")

    registry_dir: Path | None = None
    registry_store: Literal["auto", "files", "database"] = "auto"
    dataset_url: str | None = None
    # The site's shared database (LEAFGRASP_TRAINER_DATABASE_URL=postgresql+psycopg://user@host/db):
    # site dataset, registry and leadership there; wins over dataset_url. Unset: SQLite in data_dir.
    database_url: str | None = None
    leader_retry_s: float = Field(default=1.0, gt=0, le=10, description="a standby's try for the leader lock")
    private_key_path: Path | None = None
    default_model_dir: Path = DEFAULT_MODEL_DIR

    retrain_every_n: int = Field(default=64, ge=0)
    pull_interval_s: float = Field(default=5.0, gt=0)
    pull_page_size: int = Field(default=128, ge=1, le=4096)
    pull_timeout_s: float = Field(default=10.0, gt=0)
    pull_backoff_max_s: float = Field(default=30.0, gt=0)

    teacher_first_seed: int = 1000
    teacher_scenes: int = Field(default=150, ge=0)
    teacher_dataset_path: Path | None = None
    frozen_val_first_seed: int = 1900
    frozen_val_scenes: int = Field(default=40, ge=0)
    benchmark_first_seed: int = 1950
    benchmark_scenes: int = Field(default=20, ge=0)
    outcome_holdout_fraction: float = Field(default=0.2, gt=0, lt=1)

    physics_gate_first_seed: int = 32000
    physics_gate_plants: int = Field(default=20, ge=0)
    physics_gate_scale: float = Field(default=0.5, gt=0, le=1)
    gate_frozen_tolerance: int = Field(default=0, ge=0)
    # The gate replays the models as the grasp service plans: its default leaf veto unless set.
    gate_leaf_veto: float = Field(default=GraspConfig.model_fields["cnn_leaf_veto"].default, ge=0, le=1)
    gate_val_tolerance: float = Field(default=0.02, ge=0, le=1)
    gate_bench_tolerance: float = Field(default=0.05, ge=0, le=1)

    train_max_epochs: int = Field(default=200, ge=1)
    train_patience: int = Field(default=15, ge=1)
    train_max_wall_time_s: float | None = Field(default=None, gt=0)
    train_augment_copies: int = Field(default=3, ge=0)
    train_seed: int = 0

    publish_on_start: bool = True
    republish_on_discovery: bool = True

    # ------------------------------------------------------------------ derived

    @property
    def registry_path(self) -> Path:
        return self.registry_dir if self.registry_dir is not None else self.data_dir / "registry"

    @property
    def registry_in_database(self) -> bool:
        """The registry on the site dataset's database (shared by every trainer on it)."""
        if self.registry_store != "auto":
            return self.registry_store == "database"
        # "postgresql", "postgresql+psycopg", …: the backend is the URL scheme before any "+driver".
        backend = self.dataset_sqlalchemy_url.split(":", 1)[0].split("+", 1)[0]
        return self.database_url is not None or backend == "postgresql"

    @property
    def dataset_sqlalchemy_url(self) -> str:
        return self.database_url or self.dataset_url or f"sqlite:///{self.data_dir / 'dataset.db'}"

    @property
    def private_key_file(self) -> Path:
        return self.private_key_path or self.data_dir / "keys" / PRIVATE_KEY_FILENAME

    @property
    def may_generate_key(self) -> bool:
        """Only a development trainer may invent its own key (gantries must already trust it)."""
        return self.environment == "development"

    @property
    def teacher_seeds(self) -> SeedRange:
        return SeedRange(first=self.teacher_first_seed, count=self.teacher_scenes)

    @property
    def frozen_val_seeds(self) -> SeedRange:
        return SeedRange(first=self.frozen_val_first_seed, count=self.frozen_val_scenes)

    @property
    def benchmark_seeds(self) -> SeedRange:
        return SeedRange(first=self.benchmark_first_seed, count=self.benchmark_scenes)

    @property
    def gate_config(self) -> GateConfig:
        return GateConfig(val_tolerance=self.gate_val_tolerance, bench_tolerance=self.gate_bench_tolerance)

    @property
    def gate_grasp_config(self) -> GraspConfig:
        """The planner the gate replays both models with: the grasp service's hybrid, greedy."""
        return GraspConfig(mode="hybrid", cnn_leaf_veto=self.gate_leaf_veto)

    @property
    def gate_dir(self) -> Path:
        return self.data_dir / "gate"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"
