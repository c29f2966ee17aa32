"""Training jobs: one at a time, on a worker thread, from data to gate decision to release.

A job (triggered by enough new labelled samples or by a request) builds its data (the cached
teacher set merged with the site's outcome samples, outcome labels winning; the gate's outcome
hold-out removed, whole plants by a stable hash), trains GraspPointCNN with the service's thread
budget, exports to a registry staging folder with `parent` = the champion's version, and runs the
release gate against the champion — the same gate as the fleet learning benchmark
(`services.trainer.fleet_gate.decide_release`): a frozen simulated set of plants judged by the
grasp physics, and a doubly robust off-policy estimate on the held-out plants' logged outcomes,
with its interval. Every decision, pass or reject, is recorded in the registry with its numbers
(`ModelRegistry.record_decision`); on a pass the job registers a new integer version, releases it
and makes it champion. Progress (phase, epoch/total) and every number land in the job record,
which is also written to ``<data_dir>/jobs/<id>.json``.
"""

from __future__ import annotations

import asyncio
import builtins
import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from services.trainer.dataset import PatchDataset, data_snapshot, filter_samples, merge, split_by_scene
from services.trainer.fleet_gate import GateWorld, ReleaseDecision, decide_release, logged_plan, make_world
from services.trainer.gate import recipe_tag
from services.trainer.offpolicy import LoggedPlan
from services.trainer.registry import EVALUATION_FILENAME, Registry
from services.trainer.settings import TrainerSettings
from services.trainer.site_dataset import SiteDataset
from shared.errors import Conflict, LeafGraspError, ModelError, NotFound
from shared.files import write_json_atomic
from shared.model_manifest import TrainReport

__all__ = [
    "ACTIVE_STATES",
    "HOLDOUT_SALT",
    "JobCancelled",
    "JobManager",
    "JobRecord",
    "JobState",
    "split_holdout",
]

log = logging.getLogger(__name__)

JobState = Literal["queued", "running", "succeeded", "rejected", "failed"]
ACTIVE_STATES: frozenset[str] = frozenset({"queued", "running"})
HOLDOUT_SALT = "graspcnn-gate"  # another salt than training's own split: an independent hold-out
_WATERMARK_KEY = "labelled_at_last_train"
# The training loop reports each epoch with this debug message (services.trainer.train._fit_loop).
_EPOCH_MESSAGE = "epoch %d: train loss %.4f, val loss %.4f"
_TRAIN_LOGGER = "services.trainer.train"


class JobCancelled(LeafGraspError):
    code = "cancelled"
    http_status = 409


class JobRecord(BaseModel):
    job_id: str
    state: JobState
    phase: str = "queued"
    trigger: Literal["manual", "samples"]
    note: str | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    duration_s: float | None = None
    epoch: int = 0
    total_epochs: int
    data: dict[str, Any] = Field(default_factory=dict)
    parent_version: int | None = None  # registry version of the champion trained against
    candidate_model_version: str | None = None  # the manifest version string of the candidate
    version: int | None = None  # registry version, once registered (gate passed)
    metrics: TrainReport | None = None
    gate: ReleaseDecision | None = None
    released_at: datetime | None = None
    error: str | None = None
    phase_seconds: dict[str, float] = Field(default_factory=dict)  # wall time spent in each phase


def split_holdout(outcomes: PatchDataset, fraction: float) -> tuple[PatchDataset, PatchDataset]:
    """(train part, gate hold-out) of the outcome samples, whole plants by a stable hash (the site
    dataset's groups are plants: `SiteDataset.to_dataset`)."""
    if outcomes.scene_count < 2:
        return outcomes, PatchDataset.empty()
    return split_by_scene(outcomes, fraction, salt=HOLDOUT_SALT)


class _EpochProgress(logging.Filter):
    """Reads the training loop's per-epoch debug record (train.py has no callback) and aborts a
    cancelled job there; epoch records never reach the handlers unless they asked for DEBUG."""

    def __init__(
        self, on_epoch: Callable[[int], None], cancelled: threading.Event, let_through: bool
    ) -> None:
        super().__init__()
        self._on_epoch = on_epoch
        self._cancelled = cancelled
        self._let_through = let_through
        self._thread = threading.get_ident()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.msg != _EPOCH_MESSAGE or threading.get_ident() != self._thread:
            return True
        if isinstance(record.args, tuple) and record.args:
            self._on_epoch(int(record.args[0]))
        if self._cancelled.is_set():
            raise JobCancelled("training cancelled: the trainer is shutting down")
        return self._let_through


ReleaseFn = Callable[[int], datetime]  # registry version -> when it was released (thread-safe)


class JobManager:
    def __init__(
        self,
        settings: TrainerSettings,
        store: SiteDataset,
        registry: Registry,
        release: ReleaseFn,
        *,
        on_finished: Callable[[JobRecord], None] | None = None,
    ) -> None:
        self.settings = settings
        self.store = store
        self.registry = registry
        self._release = release
        self._on_finished = on_finished
        self._loop = asyncio.get_running_loop()
        self._jobs: dict[str, JobRecord] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._phase_started: float | None = None  # of the running job's current phase
        self._cancelled = threading.Event()
        self._closed = False
        self._dir = settings.jobs_dir
        self._dir.mkdir(parents=True, exist_ok=True)
        self._load_records()
        self._labelled = store.count()
        self._watermark = int(store.get_meta(_WATERMARK_KEY, "0") or 0)

    # ------------------------------------------------------------------ records

    def _load_records(self) -> None:
        for path in sorted(self._dir.glob("*.json")):
            try:
                job = JobRecord.model_validate_json(path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                log.warning("job record %s unreadable: %s", path, exc)
                continue
            if job.state in ACTIVE_STATES:
                job = job.model_copy(
                    update={
                        "state": "failed",
                        "error": "interrupted: the trainer stopped",
                        "finished_at": datetime.now(UTC),
                    }
                )
                self._persist(job)
            self._jobs[job.job_id] = job

    def _persist(self, job: JobRecord) -> None:
        try:
            write_json_atomic(self._dir / f"{job.job_id}.json", job.model_dump(mode="json"), sync_dir=True)
        except OSError as exc:
            log.error("could not write job record %s: %s", job.job_id, exc)

    def _update(self, job_id: str, *, persist: bool = True, **changes: Any) -> JobRecord:
        with self._lock:
            job = self._jobs[job_id].model_copy(update=changes)
            self._jobs[job_id] = job
        if persist:
            self._persist(job)
        return job

    def get(self, job_id: str) -> JobRecord:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise NotFound(f"no training job {job_id!r}")
        return job

    def list(self) -> list[JobRecord]:
        with self._lock:
            return sorted(self._jobs.values(), key=lambda j: j.created_at)

    def active(self) -> JobRecord | None:
        with self._lock:
            return next((j for j in self._jobs.values() if j.state in ACTIVE_STATES), None)

    # ------------------------------------------------------------------ triggering

    @property
    def new_samples(self) -> int:
        """Labelled samples stored since the last job started."""
        return max(0, self._labelled - self._watermark)

    def samples_stored(self, inserted: int) -> JobRecord | None:
        """Count newly stored samples; start a job when enough arrived (none running)."""
        self._labelled += inserted
        return self.maybe_trigger()

    def maybe_trigger(self) -> JobRecord | None:
        n = self.settings.retrain_every_n
        if self._closed or n <= 0 or self.new_samples < n or self.active() is not None:
            return None
        log.info("%d new labelled samples (every %d): retraining", self.new_samples, n)
        return self.submit("samples", note=f"{self.new_samples} new labelled samples")

    def submit(self, trigger: Literal["manual", "samples"], note: str | None = None) -> JobRecord:
        """Queue a job and start it; Conflict while another one is queued or running."""
        if self._closed:
            raise Conflict("the trainer is shutting down")
        with self._lock:
            active = next((j for j in self._jobs.values() if j.state in ACTIVE_STATES), None)
            if active is not None:
                raise Conflict(f"training job {active.job_id} is {active.state}; one job runs at a time")
            job = JobRecord(
                job_id=uuid.uuid4().hex[:12],
                state="queued",
                trigger=trigger,
                note=note,
                created_at=datetime.now(UTC),
                total_epochs=self.settings.train_max_epochs,
            )
            self._jobs[job.job_id] = job
        self._persist(job)
        # The data this job trains on is counted from here: samples arriving meanwhile trigger the next.
        self._watermark = self._labelled
        self.store.set_meta(_WATERMARK_KEY, str(self._watermark))
        self._thread = threading.Thread(
            target=self._run, args=(job.job_id,), name=f"train job {job.job_id}", daemon=True
        )
        self._thread.start()
        return job

    async def close(self, timeout_s: float = 10.0) -> None:
        """Cancel a running job (it stops at its next epoch) and wait for its thread."""
        self._closed = True
        self._cancelled.set()
        thread = self._thread
        if thread is not None and thread.is_alive():
            await asyncio.to_thread(thread.join, timeout_s)
            if thread.is_alive():
                log.warning("training thread still running after %.0f s; abandoning it", timeout_s)

    # ------------------------------------------------------------------ running

    def _run(self, job_id: str) -> None:
        started = time.perf_counter()
        self._update(job_id, state="running", phase="starting", started_at=datetime.now(UTC))
        self._phase_started = time.perf_counter()
        outcome: dict[str, Any]
        try:
            outcome = self._execute(job_id)
        except LeafGraspError as exc:
            log.warning("training job %s failed: %s", job_id, exc.message)
            outcome = {"state": "failed", "error": exc.message}
        except Exception as exc:
            log.exception("training job %s failed", job_id)
            outcome = {"state": "failed", "error": f"{type(exc).__name__}: {exc}"}
        # One update: a reader never sees a finished state with a phase still running.
        final = self._update(
            job_id,
            **outcome,
            phase="done",
            phase_seconds=self._phase(job_id, None),
            finished_at=datetime.now(UTC),
            duration_s=time.perf_counter() - started,
        )
        log.info("training job %s %s in %.1f s", job_id, final.state, final.duration_s or 0.0)
        if self._on_finished is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed during shutdown
                self._loop.call_soon_threadsafe(self._on_finished, final)

    def _phase(self, job_id: str, phase: str | None) -> dict[str, float]:
        """Enter `phase` (None: leave the last one); returns the per-phase times so far."""
        job = self.get(job_id)
        now = time.perf_counter()
        times = dict(job.phase_seconds)
        if self._phase_started is not None:
            times[job.phase] = times.get(job.phase, 0.0) + now - self._phase_started
        self._phase_started = now
        if phase is None:
            return times
        if self._cancelled.is_set():
            raise JobCancelled("training cancelled: the trainer is shutting down")
        self._update(job_id, phase=phase, phase_seconds=times)
        log.info("training job %s: %s", job_id, phase)
        return times

    def _teacher_dataset(self) -> PatchDataset:
        s = self.settings
        if s.teacher_dataset_path is not None:
            return PatchDataset.load(s.teacher_dataset_path)
        seeds = s.teacher_seeds
        if seeds.count == 0:
            return PatchDataset.empty()
        path = s.data_dir / f"teacher_{seeds.tag}_{recipe_tag()}.npz"
        if path.exists():
            return PatchDataset.load(path)
        from services.trainer.teacher import build_teacher_dataset

        t0 = time.perf_counter()
        ds = build_teacher_dataset(seeds.seeds())
        ds.save(path)
        log.info(
            "teacher data set %s: %d samples, %.1f s (cached in %s)",
            seeds.tag,
            len(ds),
            time.perf_counter() - t0,
            path,
        )
        return ds

    def _execute(self, job_id: str) -> dict[str, Any]:
        """Run the job's phases; returns the final changes (state, ...) for `_run` to apply."""
        # torch only here: the service starts (and answers) without loading it.
        import torch

        from services.trainer.export import export_result
        from services.trainer.train import TrainConfig, train_graspcnn

        s = self.settings
        torch.set_num_threads(s.threads)

        self._phase(job_id, "preparing_data")
        teacher = self._teacher_dataset()
        outcomes = self.store.to_dataset()
        outcome_train, holdout_raw = split_holdout(outcomes, s.outcome_holdout_fraction)
        holdout, _ = filter_samples(holdout_raw)
        dataset = merge(teacher, outcome_train)
        try:
            champion: int | None = self.registry.resolve("champion")
        except NotFound:
            champion = None
        parent = self.registry.manifest(champion) if champion is not None else None
        data: dict[str, Any] = {
            "teacher_samples": len(teacher),
            "outcome_samples": len(outcomes),
            "outcome_train_samples": len(outcome_train),
            "holdout_samples": len(holdout),
            "holdout_scenes": holdout.scene_count,
            "train_samples": len(dataset),
            "train_positives": dataset.positive_count,
        }
        if parent is not None and len(teacher):
            clean, _ = filter_samples(teacher)
            same = data_snapshot(clean).sample_ids_sha256 == parent.data_snapshot.sample_ids_sha256
            data["teacher_matches_champion_snapshot"] = same
        self._update(job_id, data=data, parent_version=champion)

        self._phase(job_id, "preparing_gate")
        gate_worlds = self._gate_worlds()
        holdout_plants = set(holdout_raw.scene_ids.tolist())
        holdout_plans = [logged_plan(o) for o in self.store.logged_outcomes(holdout_plants)] if holdout_plants else []
        data = {
            **data,
            "holdout_plants": len(holdout_plants),
            "holdout_logged_plans": len(holdout_plans),
            "frozen_plants": len(gate_worlds),
            "frozen_seeds": [s.physics_gate_first_seed, s.physics_gate_first_seed + s.physics_gate_plants - 1],
        }
        self._update(job_id, data=data)
        train_rewards = [int(v) for v in outcome_train.labels.tolist()]
        reward_baseline = float(sum(train_rewards) / len(train_rewards)) if train_rewards else None

        self._phase(job_id, "training")
        config = TrainConfig(
            num_threads=s.threads,
            max_epochs=s.train_max_epochs,
            patience=s.train_patience,
            max_wall_time_s=s.train_max_wall_time_s,
            augment_copies=s.train_augment_copies,
            seed=s.train_seed,
        )
        result = self._train(job_id, train_graspcnn, dataset, config)
        self._update(job_id, metrics=result.report)

        with self.registry.staging() as staging:
            self._phase(job_id, "exporting")
            # Reserved, not peeked: another trainer on the site's database may register meanwhile,
            # and the manifest names its number before the commit.
            number = self.registry.reserve_version()
            manifest = export_result(
                result, staging, version=f"graspcnn-{number}", parent=parent.version if parent else None
            )
            self._update(job_id, candidate_model_version=manifest.version)

            self._phase(job_id, "evaluating")
            decision = self._gate(staging, champion, gate_worlds, holdout_plans, reward_baseline)
            write_json_atomic(
                staging / EVALUATION_FILENAME,
                {
                    "job_id": job_id,
                    "gate": decision.model_dump(mode="json"),
                    "data": data,
                    "evaluated_at": datetime.now(UTC).isoformat(),
                },
                sync_dir=True,
            )
            self._update(job_id, gate=decision)
            if not decision.passed:
                log.info("training job %s rejected by the gate: %s", job_id, "; ".join(decision.reasons))
                self.registry.record_decision("reject", None, job_id=job_id, candidate=manifest.version,
                                              reasons=decision.reasons, **decision.numbers())
                return {"state": "rejected"}

            self._phase(job_id, "registering")
            version = self.registry.commit(staging, number)
        self.registry.set_challenger(version)
        self.registry.record_decision("pass", version, job_id=job_id, candidate=manifest.version,
                                      reasons=decision.reasons, **decision.numbers())
        self._update(job_id, version=version)

        self._phase(job_id, "releasing")
        released_at = self._release(version)
        return {"state": "succeeded", "released_at": released_at}

    def _train(self, job_id: str, train_fn: Callable[..., Any], dataset: PatchDataset, config: Any) -> Any:
        train_log = logging.getLogger(_TRAIN_LOGGER)
        let_through = train_log.getEffectiveLevel() <= logging.DEBUG

        def on_epoch(epoch: int) -> None:
            self._update(job_id, persist=False, epoch=epoch)

        progress = _EpochProgress(on_epoch, self._cancelled, let_through)
        previous_level = train_log.level
        train_log.addFilter(progress)
        train_log.setLevel(logging.DEBUG)
        try:
            return train_fn(dataset, config)
        finally:
            train_log.setLevel(previous_level)
            train_log.removeFilter(progress)

    def _gate_worlds(self) -> builtins.list[GateWorld]:
        """The frozen simulated plants, made once and cached in the gate folder (rendering and
        perceiving one takes seconds; the physics' surfaces are kept with it)."""
        s = self.settings
        if s.physics_gate_plants == 0:
            return []
        import cv2

        from services.perception.pipeline import Perception
        from services.sim.scenes import DEFAULT_CALIBRATION

        cv2.setNumThreads(s.threads)
        calib = DEFAULT_CALIBRATION.scaled(s.physics_gate_scale)
        perception = Perception()
        seeds = range(s.physics_gate_first_seed, s.physics_gate_first_seed + s.physics_gate_plants)
        return [make_world(seed, perception, calib, s.gate_dir / "physics") for seed in seeds]

    def _gate(self, candidate_dir: Path, champion: int | None, worlds: builtins.list[GateWorld],
              holdout: builtins.list[LoggedPlan], reward_baseline: float | None) -> ReleaseDecision:
        from services.grasp.cnn import GraspCNN

        threads = self.settings.threads
        candidate = GraspCNN(candidate_dir, num_threads=threads)
        candidate.canary()
        champion_cnn = None
        problem = None
        if champion is not None:
            try:
                champion_cnn = GraspCNN(self.registry.model_dir(champion), num_threads=threads)
            except ModelError as exc:
                # A champion that no longer loads must not block its own replacement; said loudly.
                log.error("champion version %d cannot be evaluated: %s", champion, exc.message)
                problem = f"champion version {champion} cannot be evaluated (judged against geometric): {exc.message}"
        decision = decide_release(candidate, champion_cnn, worlds, holdout, self.settings.gate_grasp_config,
                                  reward_baseline=reward_baseline,
                                  frozen_tolerance=self.settings.gate_frozen_tolerance)
        update: dict[str, Any] = {"champion_version": champion}
        if problem is not None:
            update["reasons"] = [problem, *decision.reasons]
        return decision.model_copy(update=update)
