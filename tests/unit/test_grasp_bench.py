"""The grasp benchmark end to end on a few scenes: every method judged, both scene sets reported."""

import json
from pathlib import Path

import pytest

from bench.grasp_bench import METHODS, TABLE2, render_markdown, report_json, run_bench
from shared.errors import BadInput

MODEL = Path("services/grasp/default_model")


@pytest.mark.slow  # the grasp benchmark itself, on three scenes
def test_bench_reports_the_mixed_and_the_crowded_sets_apart(tmp_path):
    report = run_bench(2, 50000, MODEL, dense=1, dense_seed=55000, progress=False)
    assert [s["seed"] for s in report["scenes"]] == [50000, 50001, 55000]
    assert [s["difficulty"] for s in report["scenes"]][-1] == "dense"
    for m in METHODS:
        entry = report["methods"][m.key]
        assert entry["metrics"]["osr_n"] + entry["metrics"]["correct_refusals"] == 2  # the mixed scenes only
        assert entry["metrics_dense"]["osr_n"] + entry["metrics_dense"]["correct_refusals"] == 1
    assert {"hybrid_vs_geometric", "hybrid_vs_baseline", "hybrid_vs_baseline_dense"} <= set(report["paired"])
    md = render_markdown(report)
    assert "crowded-canopy set: 1 scenes" in md and "crowded canopy (extra set)" in md
    for key in TABLE2:
        assert report["methods"][key]["label"] in md
    json.loads(report_json(report))  # the file it writes is valid JSON


def test_bench_refuses_training_seeds_and_overlapping_sets():
    with pytest.raises(BadInput, match="training"):
        run_bench(2, 1000, MODEL, progress=False)
    with pytest.raises(BadInput, match="overlap the mixed"):
        run_bench(5, 50000, MODEL, dense=2, dense_seed=50003, progress=False)
