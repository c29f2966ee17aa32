"""Evaluation gate: a worse model is rejected, an equal or better one passes; cached gate data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from services.trainer import gate as gate_module
from services.trainer.dataset import PatchDataset
from services.trainer.gate import (
    BenchmarkSlice,
    GateConfig,
    GateData,
    SeedRange,
    decide_gate,
    evaluate_model,
    onnx_scorer,
    run_benchmark,
    score_metrics,
)
from services.trainer.settings import DEFAULT_MODEL_DIR
from shared.patch_spec import PATCH_CHANNELS

GEOMETRIC = PATCH_CHANNELS.index("geometric")


def synthetic_val(n: int = 200, seed: int = 0) -> PatchDataset:
    """Labels written into the geometric channel's centre, so a scorer can be exactly right."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.3).astype(np.uint8)
    p = rng.uniform(0, 1, (n, 9, 32, 32)).astype(np.float32)
    p[:, GEOMETRIC, 16, 16] = labels
    return PatchDataset(
        p,
        labels,
        np.array([f"s{i % 10}" for i in range(n)]),
        np.full(n, "teacher"),
        np.array([f"v{i}" for i in range(n)]),
    )


def synthetic_slice(scenes: int = 10, per_scene: int = 6, seed: int = 1) -> BenchmarkSlice:
    """Per scene: candidate 0 is the teacher's best (good), candidate 1 scores 0.8 of it (not good),
    the last one is invalid. The patch centre carries the geometric score."""
    rng = np.random.default_rng(seed)
    geometric = np.tile(np.linspace(1.0, 0.5, per_scene, dtype=np.float32), scenes)
    geometric[1::per_scene] = 0.8
    valid = np.ones(scenes * per_scene, bool)
    valid[per_scene - 1 :: per_scene] = False
    good = np.zeros_like(valid)
    good[0::per_scene] = True
    patches = rng.uniform(0, 1, (scenes * per_scene, 9, 32, 32)).astype(np.float32)
    patches[:, GEOMETRIC, 16, 16] = geometric
    return BenchmarkSlice(
        scene_ids=np.array([f"b{i}" for i in range(scenes + 1)]),  # one scene without a valid candidate
        scene_index=np.repeat(np.arange(scenes, dtype=np.int32), per_scene),
        patches=patches,
        geometric=geometric,
        valid=valid,
        good=good,
    )


def oracle(patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Right on the validation set, agrees with the teacher on the benchmark."""
    return patches[:, GEOMETRIC, 16, 16].astype(np.float32)


def inverted(patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Wrong on every validation sample; on the benchmark, sure that everything but the teacher's
    best is good, which pulls the hybrid onto a weaker (still valid) candidate."""
    return (patches[:, GEOMETRIC, 16, 16] < 0.9).astype(np.float32)


def coin(patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    return np.full(len(patches), 0.5, np.float32)


def test_score_metrics() -> None:
    labels = np.array([1, 1, 0, 0, 0, 0], np.uint8)
    m = score_metrics(np.array([0.9, 0.2, 0.1, 0.1, 0.6, 0.0]), labels)
    assert (m.samples, m.positives) == (6, 2)
    assert m.accuracy == pytest.approx(4 / 6)
    assert m.accuracy_positive == pytest.approx(0.5) and m.accuracy_negative == pytest.approx(0.75)
    assert m.balanced_accuracy == pytest.approx(0.625)
    assert m.bce is not None and m.bce > 0
    empty = score_metrics(np.empty(0), np.empty(0, np.uint8))
    assert empty.samples == 0 and empty.balanced_accuracy is None


def test_benchmark_replays_the_hybrid_decision() -> None:
    bench = synthetic_slice()
    geometric_only = run_benchmark(None, bench)
    assert (geometric_only.scenes, geometric_only.plans, geometric_only.good_share) == (11, 10, 1.0)
    assert oracle_result(bench).good_share == 1.0
    # An inverted CNN moves the hybrid choice off the teacher's best, never onto an invalid one.
    bad = run_benchmark(inverted, bench)
    assert bad.good_share == 0.0 and bad.decided_by == {"hybrid": 10}
    assert bad.mean_relative_score is not None and bad.mean_relative_score < 1.0
    # Undecided scores (confidence 0) leave the geometric choice: the hybrid's fallback.
    assert run_benchmark(coin, bench).decided_by == {"geometric_fallback": 10}


def oracle_result(bench: BenchmarkSlice) -> gate_module.BenchMetrics:
    return run_benchmark(oracle, bench)


def test_worse_model_is_rejected_equal_or_better_passes() -> None:
    val, holdout, bench = synthetic_val(), synthetic_val(40, seed=5), synthetic_slice()
    champion = evaluate_model(oracle, val, holdout, bench)
    assert champion.validation.balanced_accuracy == 1.0 and champion.benchmark.good_share == 1.0
    assert set(champion.validation_parts) == {"teacher", "outcome"}

    worse = decide_gate(evaluate_model(inverted, val, holdout, bench), champion, champion_version=1)
    assert not worse.passed
    assert any("balanced accuracy" in r and "<" in r for r in worse.reasons)
    assert any("good share" in r and "<" in r for r in worse.reasons)
    assert worse.deltas["balanced_accuracy"] == pytest.approx(-1.0)

    equal = decide_gate(evaluate_model(oracle, val, holdout, bench), champion, champion_version=1)
    assert equal.passed and equal.deltas["good_share"] == 0.0

    weak_champion = evaluate_model(coin, val, holdout, bench)
    better = decide_gate(champion, weak_champion)
    assert better.passed and better.deltas["balanced_accuracy"] == pytest.approx(0.5)


def test_tolerances_and_unmeasurable_sets() -> None:
    val, bench = synthetic_val(), synthetic_slice()
    champion = evaluate_model(oracle, val, PatchDataset.empty(), bench)

    def slightly_worse(patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        out = oracle(patches)
        out[:3] = 1 - out[:3]  # 3 of 200 validation samples wrong
        return out

    candidate = evaluate_model(slightly_worse, val, PatchDataset.empty(), bench)
    assert candidate.validation.balanced_accuracy is not None and candidate.validation.balanced_accuracy < 1.0
    assert decide_gate(candidate, champion, GateConfig(val_tolerance=0.05)).passed
    assert not decide_gate(candidate, champion, GateConfig(val_tolerance=0.0)).passed
    # Empty sets cannot be measured: they do not block, and the reasons say so.
    nothing = evaluate_model(oracle, PatchDataset.empty(), PatchDataset.empty(), BenchmarkSlice.empty())
    decision = decide_gate(nothing, nothing)
    assert decision.passed and any("not applied" in r for r in decision.reasons)
    assert decide_gate(candidate, None).reasons == ["no champion to compare with"]


@pytest.mark.slow  # builds gate data from generated scenes and benchmarks two models
def test_real_models_on_real_gate_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The shipped model against an untrained one, on one generated scene of each kind."""
    data = GateData.load_or_build(tmp_path, SeedRange(first=1900, count=1), SeedRange(first=1950, count=1))
    assert len(data.frozen) > 0 and len(data.bench) == 1 and data.bench.valid.any()
    assert data.frozen_path.exists() and data.bench_path.exists()
    assert run_benchmark(None, data.bench).good_share == 1.0  # the teacher agrees with itself

    # Built once: a second load reads the cache (building again would fail here).
    def no_build(*args: object, **kwargs: object) -> None:
        raise AssertionError("gate data rebuilt")

    monkeypatch.setattr(gate_module, "build_frozen_validation", no_build)
    monkeypatch.setattr(gate_module, "build_benchmark", no_build)
    cached = GateData.load_or_build(tmp_path, SeedRange(first=1900, count=1), SeedRange(first=1950, count=1))
    assert cached.fingerprint() == data.fingerprint()
    np.testing.assert_array_equal(cached.bench.patches, data.bench.patches)

    champion_scorer, version = onnx_scorer(DEFAULT_MODEL_DIR)
    champion = evaluate_model(champion_scorer, data.frozen, PatchDataset.empty(), data.bench)
    assert champion.validation.balanced_accuracy is not None and champion.validation.balanced_accuracy > 0.6

    import torch

    from services.trainer.export import export_model
    from services.trainer.model import GraspPointCNN
    from shared.model_manifest import DataSnapshot, load_manifest

    torch.manual_seed(0)
    untrained = GraspPointCNN().eval()
    shipped = load_manifest(DEFAULT_MODEL_DIR / "manifest.json")
    export_model(
        untrained,
        tmp_path / "untrained",
        report=shipped.metrics,
        snapshot=DataSnapshot(sample_count=0, sample_ids_sha256="0" * 64, scene_count=0, positive_count=0),
        parent=version,
    )
    candidate_scorer, _ = onnx_scorer(tmp_path / "untrained")
    candidate = evaluate_model(candidate_scorer, data.frozen, PatchDataset.empty(), data.bench)
    # An untrained net answers ~0.49 for everything: balanced accuracy 0.5.
    assert candidate.validation.balanced_accuracy == pytest.approx(0.5)
    decision = decide_gate(candidate, champion, champion_version=1)
    assert not decision.passed, decision.reasons
    assert decide_gate(champion, champion).passed
