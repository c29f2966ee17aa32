"""The evaluation gate: a candidate GraspPointCNN is released only if it is no worse than the champion.

Two measures, both computed on the exported ONNX graphs (what gantries would run):

(a) a frozen validation set: teacher samples from fixed scene seeds (default 1900–1939, never
    trained on), built once and cached in the data dir, plus the held-out share of the outcome
    samples (whole scenes, chosen by a stable hash, never trained on). Gate metric: balanced
    accuracy at threshold 0.5 (classes are unbalanced: about one positive in four).
(b) a fixed benchmark slice: generated scenes (default seeds 1950–1969). Each scene's candidates
    (patches, geometric scores, whether pre-grasp validation accepts them) are precomputed once
    and cached, so the gate renders nothing: per scene the hybrid decision runs with each model's
    scores on the first leaf the planner would use, and the plan counts as good when the chosen
    candidate is valid and the teacher scores it within `good_share` of the leaf's best valid
    candidate (default: at least 95 % of it; the top candidates of a leaf score within a few
    per cent of each other, so a looser margin would call almost any choice good).

A candidate passes when metric(a) >= champion - `val_tolerance` and good-share(b) >=
champion - `bench_tolerance`. A measure that cannot be computed (empty set) does not block.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from services.trainer.dataset import PatchDataset, filter_samples
from shared.errors import BadInput
from shared.files import save_npz_atomic
from shared.patch_spec import PatchSpec

__all__ = [
    "GOOD_SHARE",
    "BenchMetrics",
    "BenchmarkSlice",
    "GateConfig",
    "GateData",
    "GateDecision",
    "ModelEvaluation",
    "Scorer",
    "SeedRange",
    "ValMetrics",
    "build_benchmark",
    "build_frozen_validation",
    "decide_gate",
    "evaluate_model",
    "onnx_scorer",
    "recipe_tag",
    "run_benchmark",
    "score_metrics",
]

log = logging.getLogger(__name__)

# Raw patches [N, 9, 32, 32] float32 -> probabilities [N].
Scorer = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float32]]
_FORMAT_VERSION = 1
# A benchmark plan is good when its choice scores at least this share of the best valid teacher
# score on the leaf. Measured on seeds 1950-1969: geometric-only and the default model 1.0, random
# CNN scores 0.95, CNN scores that invert the geometric map 0.55-0.70.
GOOD_SHARE = 0.95
_SPEC = PatchSpec()


class SeedRange(BaseModel):
    """`count` scene seeds from `first` (scenes are rendered at the teacher's half resolution)."""

    model_config = ConfigDict(frozen=True)

    first: int
    count: int = Field(ge=0)

    def seeds(self) -> range:
        return range(self.first, self.first + self.count)

    @property
    def tag(self) -> str:
        return f"{self.first}-{self.first + self.count - 1}" if self.count else f"{self.first}-none"


class GateConfig(BaseModel):
    model_config = ConfigDict(frozen=True)

    val_tolerance: float = Field(0.02, ge=0, le=1)
    bench_tolerance: float = Field(0.05, ge=0, le=1)  # one plan in 20 scenes


class ValMetrics(BaseModel):
    samples: int
    positives: int
    accuracy: float | None = None
    balanced_accuracy: float | None = None
    accuracy_positive: float | None = None
    accuracy_negative: float | None = None
    bce: float | None = None  # unweighted binary cross-entropy of the probabilities


class BenchMetrics(BaseModel):
    scenes: int  # scenes in the slice
    plans: int  # scenes with at least one valid candidate (the rest are no_target for any model)
    good: int
    good_share: float | None = None
    mean_relative_score: float | None = None  # teacher score of the choice / best valid, averaged
    decided_by: dict[str, int] = Field(default_factory=dict)


class ModelEvaluation(BaseModel):
    validation: ValMetrics  # frozen teacher set + outcome hold-out, together (the gate's measure a)
    validation_parts: dict[str, ValMetrics] = Field(default_factory=dict)  # "teacher", "outcome"
    benchmark: BenchMetrics
    seconds: float = 0.0


class GateDecision(BaseModel):
    passed: bool
    reasons: list[str]
    candidate: ModelEvaluation
    champion: ModelEvaluation | None
    champion_version: int | None
    val_metric: str = "balanced_accuracy"
    val_tolerance: float
    bench_tolerance: float
    deltas: dict[str, float | None] = Field(default_factory=dict)  # candidate - champion


# --------------------------------------------------------------------------------------------
# Metrics


def score_metrics(scores: npt.NDArray[np.floating[Any]], labels: npt.NDArray[np.integer[Any]]) -> ValMetrics:
    """Accuracies at 0.5 and the BCE of probabilities `scores` against 0/1 `labels`."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1) == 1
    if s.shape != y.shape:
        raise BadInput(f"{s.size} scores for {y.size} labels")
    n = int(s.size)
    if n == 0:
        return ValMetrics(samples=0, positives=0)
    pred = s > 0.5
    correct = pred == y
    acc_pos = float(correct[y].mean()) if y.any() else None
    acc_neg = float(correct[~y].mean()) if (~y).any() else None
    parts = [a for a in (acc_pos, acc_neg) if a is not None]
    p = np.clip(s, 1e-7, 1 - 1e-7)
    bce = float(-np.mean(np.where(y, np.log(p), np.log(1 - p))))
    return ValMetrics(
        samples=n,
        positives=int(y.sum()),
        accuracy=float(correct.mean()),
        balanced_accuracy=float(np.mean(parts)),
        accuracy_positive=acc_pos,
        accuracy_negative=acc_neg,
        bce=bce,
    )


# --------------------------------------------------------------------------------------------
# Benchmark slice


@dataclass(frozen=True)
class BenchmarkSlice:
    """Per scene, the candidates of the leaf the planner would use (the first ranked leaf with a
    valid candidate): raw patches, geometric scores, validity and the teacher's "good" flag.

    Flat arrays over all candidates; `scene_index[i]` says whose candidate row i is.
    """

    scene_ids: npt.NDArray[np.str_]  # [S] every scene of the slice, no_target ones included
    scene_index: npt.NDArray[np.int32]  # [M]
    patches: npt.NDArray[np.float32]  # [M, 9, 32, 32]
    geometric: npt.NDArray[np.float32]  # [M]
    valid: npt.NDArray[np.bool_]  # [M]
    good: npt.NDArray[np.bool_]  # [M]

    @classmethod
    def empty(cls) -> BenchmarkSlice:
        return cls(
            np.empty(0, "<U1"),
            np.empty(0, np.int32),
            np.empty((0, *_SPEC.shape), np.float32),
            np.empty(0, np.float32),
            np.empty(0, bool),
            np.empty(0, bool),
        )

    def __len__(self) -> int:
        return int(self.scene_ids.size)

    def save(self, path: Path) -> None:
        save_npz_atomic(
            path,
            format_version=np.array(_FORMAT_VERSION),
            scene_ids=self.scene_ids,
            scene_index=self.scene_index,
            patches=self.patches,
            geometric=self.geometric,
            valid=self.valid,
            good=self.good,
        )

    @classmethod
    def load(cls, path: Path) -> BenchmarkSlice:
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["format_version"]) != _FORMAT_VERSION:
                    raise BadInput(f"{path}: benchmark slice format {int(data['format_version'])}")
                scene_ids = data["scene_ids"]
                return cls(
                    scene_ids if scene_ids.size else np.empty(0, "<U1"),
                    data["scene_index"].astype(np.int32),
                    data["patches"].astype(np.float32),
                    data["geometric"].astype(np.float32),
                    data["valid"].astype(bool),
                    data["good"].astype(bool),
                )
        except (OSError, KeyError, ValueError, EOFError) as exc:
            raise BadInput(f"{path}: not a readable benchmark slice: {exc}") from exc


def build_benchmark(seeds: Sequence[int] | range, *, good_share: float | None = None) -> BenchmarkSlice:
    """Generate and perceive each seed's scene once; keep its planning leaf's candidates."""
    # Imported here: building needs the simulator and perception, evaluating needs neither.
    from services.grasp.candidates import extract_patches, top_candidates
    from services.grasp.config import GraspConfig
    from services.grasp.leaf_selection import eligible, score_leaves
    from services.grasp.planner import GraspPlanner
    from services.grasp.score_maps import compute_score_maps
    from services.grasp.validation import validate_point
    from services.perception.pipeline import Perception
    from services.sim.scenes import DEFAULT_CALIBRATION, generate_scene
    from services.trainer.teacher import TRAINING_SCALE

    share = GOOD_SHARE if good_share is None else good_share
    calib = DEFAULT_CALIBRATION.scaled(TRAINING_SCALE)
    cfg = GraspConfig()
    perception = Perception()
    scene_ids: list[str] = []
    rows: list[tuple[int, npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_]]] = []
    for seed in seeds:
        generated = generate_scene(seed, None, calib)
        scene = perception.perceive(
            generated.pair.left_bgr, generated.pair.right_bgr, calib, scene_id=generated.name,
            camera_pose=generated.camera_pose,
        )
        s = len(scene_ids)
        scene_ids.append(generated.name)
        approach = scene.info.approach_in_camera()
        ranked = score_leaves([leaf for leaf in scene.leaves if eligible(leaf, cfg, approach)], calib, cfg)
        # The planner's loop (services.grasp.planner), without a model: which leaf it would plan
        # on does not depend on the CNN, only which of that leaf's candidates it picks.
        for leaf_score in ranked[: cfg.leaves_to_try]:
            leaf = leaf_score.leaf
            maps = compute_score_maps(
                scene.depth_m, scene.labels, scene.stem_mask, leaf.id, leaf.bbox_px, calib, approach, cfg
            )
            pixels = top_candidates(maps, cfg.candidates, cfg.candidate_separation_px)
            if len(pixels) == 0:
                continue
            valid = np.array(
                [
                    validate_point(
                        (int(u), int(v)),
                        GraspPlanner._point(scene, int(u), int(v)),
                        leaf.id,
                        scene.depth_m,
                        scene.labels,
                        scene.stem_mask,
                        calib,
                        cfg,
                        down_cam=approach,
                        midrib_angle_rad=leaf.axis_angle_rad,
                    )
                    is None
                    for u, v in pixels
                ],
                dtype=bool,
            )
            if not valid.any():
                continue
            patches = extract_patches(maps, pixels, calib, cfg.patch_footprint_m).astype(np.float32)
            s_cv = maps.geometric[pixels[:, 1] - maps.y0, pixels[:, 0] - maps.x0].astype(np.float32)
            rows.append((s, patches, s_cv, valid))
            break
    if not rows:
        empty = BenchmarkSlice.empty()
        return BenchmarkSlice(
            np.array(scene_ids) if scene_ids else empty.scene_ids,
            empty.scene_index,
            empty.patches,
            empty.geometric,
            empty.valid,
            empty.good,
        )
    good_parts = []
    for _, _, s_cv, valid in rows:
        best = float(s_cv[valid].max())
        good_parts.append(valid & (s_cv >= share * best))
    return BenchmarkSlice(
        scene_ids=np.array(scene_ids),
        scene_index=np.concatenate([np.full(len(r[2]), r[0], np.int32) for r in rows]),
        patches=np.nan_to_num(np.concatenate([r[1] for r in rows]), nan=0.0),
        geometric=np.concatenate([r[2] for r in rows]),
        valid=np.concatenate([r[3] for r in rows]),
        good=np.concatenate(good_parts),
    )


def run_benchmark(scorer: Scorer | None, bench: BenchmarkSlice, grasp_config: Any = None) -> BenchMetrics:
    """The hybrid decision on every scene of `bench` with `scorer`'s CNN scores (None: geometric)."""
    from services.grasp.config import GraspConfig
    from services.grasp.decision import decide

    cfg = grasp_config or GraspConfig()
    all_scores = scorer(bench.patches) if (scorer is not None and len(bench.patches)) else None
    good = 0
    plans = 0
    relative: list[float] = []
    decided: dict[str, int] = {}
    for s in np.unique(bench.scene_index):
        rows = np.flatnonzero(bench.scene_index == s)
        s_cv = bench.geometric[rows]
        s_ml = None if all_scores is None else np.asarray(all_scores, np.float32)[rows]
        decision = decide(s_cv, s_ml, cfg)
        decided[decision.decided_by] = decided.get(decision.decided_by, 0) + 1
        order = np.argsort(-decision.scores, kind="stable")
        valid = bench.valid[rows]
        chosen = next((int(i) for i in order if valid[i]), None)
        if chosen is None:
            continue
        plans += 1
        good += int(bench.good[rows][chosen])
        relative.append(float(s_cv[chosen]) / max(float(s_cv[valid].max()), 1e-9))
    return BenchMetrics(
        scenes=len(bench),
        plans=plans,
        good=good,
        good_share=good / plans if plans else None,
        mean_relative_score=float(np.mean(relative)) if relative else None,
        decided_by=decided,
    )


# --------------------------------------------------------------------------------------------
# Frozen validation set


def build_frozen_validation(seeds: Sequence[int] | range) -> PatchDataset:
    """Teacher samples of fixed scenes, filtered as training filters (NaN depth encoded as 0)."""
    from services.trainer.teacher import build_teacher_dataset

    raw = build_teacher_dataset(seeds)
    clean, _ = filter_samples(raw)
    return clean


# --------------------------------------------------------------------------------------------
# Evaluation and decision


def _score(scorer: Scorer, ds: PatchDataset) -> npt.NDArray[np.float32]:
    if not len(ds):
        return np.empty(0, np.float32)
    return np.asarray(scorer(ds.patches), np.float32).reshape(-1)


def evaluate_model(
    scorer: Scorer,
    frozen: PatchDataset,
    holdout: PatchDataset,
    bench: BenchmarkSlice,
    grasp_config: Any = None,
) -> ModelEvaluation:
    t0 = time.perf_counter()
    s_frozen = _score(scorer, frozen)
    s_hold = _score(scorer, holdout)
    parts = {"teacher": score_metrics(s_frozen, frozen.labels)}
    if len(holdout):
        parts["outcome"] = score_metrics(s_hold, holdout.labels)
    together = score_metrics(
        np.concatenate([s_frozen, s_hold]), np.concatenate([frozen.labels, holdout.labels])
    )
    bench_metrics = run_benchmark(scorer, bench, grasp_config)
    return ModelEvaluation(
        validation=together, validation_parts=parts, benchmark=bench_metrics, seconds=time.perf_counter() - t0
    )


def _delta(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def decide_gate(
    candidate: ModelEvaluation,
    champion: ModelEvaluation | None,
    config: GateConfig | None = None,
    *,
    champion_version: int | None = None,
) -> GateDecision:
    """Pass iff the candidate is no worse than the champion on (a) and (b) within the tolerances."""
    config = config or GateConfig()
    reasons: list[str] = []
    passed = True
    deltas: dict[str, float | None] = {}
    if champion is None:
        reasons.append("no champion to compare with")
    else:
        c_val, k_val = candidate.validation.balanced_accuracy, champion.validation.balanced_accuracy
        c_b, k_b = candidate.benchmark.good_share, champion.benchmark.good_share
        deltas = {
            "balanced_accuracy": _delta(c_val, k_val),
            "accuracy": _delta(candidate.validation.accuracy, champion.validation.accuracy),
            "bce": _delta(candidate.validation.bce, champion.validation.bce),
            "good_share": _delta(c_b, k_b),
            "mean_relative_score": _delta(
                candidate.benchmark.mean_relative_score, champion.benchmark.mean_relative_score
            ),
        }
        if c_val is None or k_val is None:
            reasons.append("validation set empty: measure (a) not applied")
        elif c_val < k_val - config.val_tolerance:
            passed = False
            reasons.append(
                f"validation balanced accuracy {c_val:.4f} < champion {k_val:.4f} - {config.val_tolerance:g}"
            )
        else:
            reasons.append(f"validation balanced accuracy {c_val:.4f} vs champion {k_val:.4f}: ok")
        if c_b is None or k_b is None:
            reasons.append("benchmark slice has no plannable scene: measure (b) not applied")
        elif c_b < k_b - config.bench_tolerance:
            passed = False
            reasons.append(
                f"benchmark good share {c_b:.4f} < champion {k_b:.4f} - {config.bench_tolerance:g}"
            )
        else:
            reasons.append(f"benchmark good share {c_b:.4f} vs champion {k_b:.4f}: ok")
    for value in deltas.values():
        if value is not None and not math.isfinite(value):
            passed = False
            reasons.append("a metric is not finite")
            break
    return GateDecision(
        passed=passed,
        reasons=reasons,
        candidate=candidate,
        champion=champion,
        champion_version=champion_version,
        val_tolerance=config.val_tolerance,
        bench_tolerance=config.bench_tolerance,
        deltas=deltas,
    )


def onnx_scorer(model_dir: Path, *, threads: int = 1) -> tuple[Scorer, str]:
    """A scorer running the verified ONNX model in `model_dir` (and its version string).

    The canary batch runs first: a model whose scores differ from its manifest's is refused.
    """
    from services.grasp.cnn import GraspCNN

    cnn = GraspCNN(model_dir, num_threads=threads)
    cnn.canary()
    return cnn.predict, cnn.version


# --------------------------------------------------------------------------------------------
# Cached gate data


def recipe_tag() -> str:
    """Short hash of everything that shapes generated teacher data besides the seeds: grasp and
    perception configs, the teacher's settings, the calibration and scale, the benchmark margin.
    Cache file names carry it, so a changed default (say, d_safe) never reuses stale data."""
    from dataclasses import asdict

    from services.grasp.config import GraspConfig
    from services.perception.pipeline import PerceptionConfig
    from services.sim.scenes import DEFAULT_CALIBRATION
    from services.trainer.teacher import TRAINING_SCALE, TeacherConfig

    parts = [
        GraspConfig().model_dump_json(),
        PerceptionConfig().model_dump_json(),
        json.dumps(asdict(TeacherConfig()), sort_keys=True),
        DEFAULT_CALIBRATION.model_dump_json(),
        repr((TRAINING_SCALE, GOOD_SHARE, _FORMAT_VERSION)),
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:10]


@dataclass(frozen=True)
class GateData:
    frozen: PatchDataset
    bench: BenchmarkSlice
    frozen_path: Path
    bench_path: Path

    @classmethod
    def load_or_build(
        cls,
        directory: Path,
        frozen_seeds: SeedRange,
        bench_seeds: SeedRange,
        *,
        progress: Callable[[str], None] | None = None,
    ) -> GateData:
        """Load the cached frozen set and benchmark slice from `directory`, building what is missing
        (file names carry the seed ranges and `recipe_tag`: another definition is another file,
        never a rewrite)."""
        directory.mkdir(parents=True, exist_ok=True)
        tag = recipe_tag()
        frozen_path = directory / f"frozen_val_{frozen_seeds.tag}_{tag}.npz"
        bench_path = directory / f"benchmark_{bench_seeds.tag}_{tag}.npz"
        if frozen_path.exists():
            frozen = PatchDataset.load(frozen_path)
        else:
            if progress:
                progress("building frozen validation set")
            t0 = time.perf_counter()
            frozen = (
                build_frozen_validation(frozen_seeds.seeds()) if frozen_seeds.count else PatchDataset.empty()
            )
            frozen.save(frozen_path)
            log.info(
                "frozen validation set %s: %d samples in %.1f s",
                frozen_seeds.tag,
                len(frozen),
                time.perf_counter() - t0,
            )
        if bench_path.exists():
            bench = BenchmarkSlice.load(bench_path)
        else:
            if progress:
                progress("building benchmark slice")
            t0 = time.perf_counter()
            bench = build_benchmark(bench_seeds.seeds()) if bench_seeds.count else BenchmarkSlice.empty()
            bench.save(bench_path)
            log.info(
                "benchmark slice %s: %d scenes, %d candidates in %.1f s",
                bench_seeds.tag,
                len(bench),
                len(bench.patches),
                time.perf_counter() - t0,
            )
        return cls(frozen, bench, frozen_path, bench_path)

    def fingerprint(self) -> str:
        """Identifies the gate data (recorded with each decision)."""
        h = hashlib.sha256()
        h.update("\n".join(sorted(self.frozen.sample_ids.tolist())).encode())
        h.update(self.bench.scene_ids.astype(str).tobytes())
        h.update(self.bench.patches.tobytes())
        return h.hexdigest()[:16]
