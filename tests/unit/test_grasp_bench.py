"""The grasp benchmark end to end on a few scenes: every method judged under both judges, the
scene sets reported apart; the seed ranges disjoint."""

import json
from itertools import combinations
from pathlib import Path

import pytest

from bench.grasp_bench import METHODS, TABLE2, render_markdown, report_json, run_bench
from bench.judge import FAILURE_REASONS
from bench.seeds import BENCH_SETS, LEAF_VETO_VALIDATION_SEEDS, RESERVED_SEEDS, VALIDATION_SEEDS
from services.grasp.config import GraspConfig
from shared.errors import BadInput

MODEL = Path("services/grasp/default_model")


@pytest.mark.slow  # the grasp benchmark itself, on three scenes
def test_bench_reports_the_mixed_and_the_crowded_sets_apart(tmp_path):
    report = run_bench(2, 50000, MODEL, dense=1, dense_seed=55000, tilted=1, progress=False)
    assert [s["seed"] for s in report["scenes"]] == [50000, 50001, 55000, 57000]
    assert [s["difficulty"] for s in report["scenes"]][2:] == [BENCH_SETS["crowded"].difficulty,
                                                              BENCH_SETS["tilted-without-pose"].difficulty]
    assert report["meta"]["sets"]["tilted-without-pose"]["camera_pose_reported"] is False
    for m in METHODS:
        entry = report["methods"][m.key]
        assert entry["metrics"]["osr_n"] + entry["metrics"]["correct_refusals"] == 2  # the mixed scenes only
        assert entry["metrics_dense"]["osr_n"] + entry["metrics_dense"]["correct_refusals"] == 1
        for name in ("mixed", "crowded", "tilted-without-pose"):
            for mode in ("physics", "image"):
                m = entry["sets"][name][mode]
                assert set(m["failures"]) <= {*FAILURE_REASONS, "no_target", "error"}
                assert sum(m["failures"].values()) == m["osr_n"] - round((m["osr"] or 0) * m["osr_n"] / 100)
    assert {"hybrid_vs_geometric", "hybrid_vs_baseline", "hybrid_vs_baseline_dense",
            "hybrid_vs_baseline_tilted"} <= set(report["paired"]) & set(report["paired_image"])
    md = render_markdown(report)
    assert "Failures by rule, every method and set (physics judge / old image judge)" in md
    assert "edge_margin_mm` = 8.24" in md
    assert "crowded set: 1 scenes" in md and "crowded canopy (extra set)" in md
    for key in TABLE2:
        assert report["methods"][key]["label"] in md
    veto = GraspConfig().cnn_leaf_veto  # the report says which leaf veto its hybrid ran with
    assert report["methods"]["hybrid"]["config"]["cnn_leaf_veto"] == veto and f"hybrid leaf veto {f'{veto:g}' if veto else 'off'}" in md
    json.loads(report_json(report))  # the file it writes is valid JSON


def test_bench_refuses_training_seeds_and_overlapping_sets():
    with pytest.raises(BadInput, match="training"):
        run_bench(2, 1000, MODEL, progress=False)
    with pytest.raises(BadInput, match="overlap the mixed"):
        run_bench(5, 50000, MODEL, dense=2, dense_seed=50003, progress=False)


def test_every_seed_range_is_disjoint_from_every_other():
    ranges = {**RESERVED_SEEDS, **{f"bench {name}": spec.seeds for name, spec in BENCH_SETS.items()}}
    for (a, ra), (b, rb) in combinations(ranges.items(), 2):
        assert ra.stop <= rb.start or rb.stop <= ra.start, f"{a} {ra} overlaps {b} {rb}"
    with pytest.raises(BadInput, match="validation"):
        run_bench(2, VALIDATION_SEEDS.start, MODEL, progress=False)


def test_the_leaf_veto_is_chosen_on_validation_seeds_only():
    # Inside the validation range, so disjoint from every benchmark, learning and test range above;
    # and clear of bench/validation.py's twins (20000 + 1000 per set, up to 1000 seeds each).
    assert VALIDATION_SEEDS.start + 1000 * len(BENCH_SETS) <= LEAF_VETO_VALIDATION_SEEDS.start
    assert LEAF_VETO_VALIDATION_SEEDS.stop <= VALIDATION_SEEDS.stop


def test_the_bench_runs_hybrid_as_the_service_ships_it():
    # Table 2/3 measure the grasp service's default hybrid (its leaf veto included), not a copy.
    methods = {m.key: m.config for m in METHODS}
    assert methods["hybrid"] == GraspConfig(mode="hybrid") == GraspConfig()
    assert all(c.cnn_leaf_veto == GraspConfig().cnn_leaf_veto for k, c in methods.items()
               if c is not None and c.mode == "hybrid")
