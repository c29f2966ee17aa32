"""bench/leaf_veto_validation.py's bookkeeping: paired counts and where two methods choose differently."""

from bench.leaf_veto_validation import LEVEL_SEEDS, MAX_PLANTS, main, summarise
from bench.seeds import LEAF_VETO_VALIDATION_SEEDS


def _plan(ok, leaf, pixel):
    return {"success": ok, "reason": "sampled" if ok else "blocked", "leaf": leaf, "pixel": pixel, "s_ml": 0.5,
            "vetoed": False}


def test_differences_are_counted_by_leaf_and_by_point_with_who_wins_there():
    rows = [
        # the veto moved to leaf 2 and sampled where geometric's leaf 1 failed: a leaf win
        {"level": "compound", "plans": {"geometric": _plan(False, 1, [10, 10]), "neural": _plan(False, 1, [12, 10]),
                                        "hybrid": _plan(False, 1, [10, 10]),
                                        "hybrid-veto-0.5": _plan(True, 2, [40, 40])}},
        # same leaf, another point, both sampled
        {"level": "crowded", "plans": {"geometric": _plan(True, 1, [10, 10]), "neural": _plan(True, 1, [12, 10]),
                                       "hybrid": _plan(True, 1, [12, 10]), "hybrid-veto-0.5": _plan(True, 1, [12, 10])}},
    ]
    s = summarise(rows, [0.0, 0.5])
    d = s["all"]["differences"]
    assert d["hybrid-veto-0.5 vs geometric"]["leaf"] == {"plans": 1, "wins": 1, "losses": 0, "both_ok": 0}
    assert d["hybrid-veto-0.5 vs geometric"]["point"] == {"plans": 1, "wins": 0, "losses": 0, "both_ok": 1}
    assert d["hybrid-veto-0.5 vs hybrid"]["leaf"]["plans"] == 1 and d["hybrid-veto-0.5 vs hybrid"]["point"]["plans"] == 0
    assert d["neural vs hybrid"]["point"]["plans"] == 1  # compound: 12 vs 10; crowded: the same pixel
    m = s["compound"]["methods"]["hybrid-veto-0.5"]
    assert m["success"] == 100.0 and m["vs_geometric"] == {"wins": 1, "losses": 0, "p": 1.0}
    assert s["compound"]["methods"]["geometric"]["failures"] == {"blocked": 1}


def test_levels_stay_inside_the_veto_validation_seeds_and_bad_arguments_exit_2():
    for first in LEVEL_SEEDS.values():
        assert first in LEAF_VETO_VALIDATION_SEEDS and first + MAX_PLANTS - 1 in LEAF_VETO_VALIDATION_SEEDS
    ends = sorted(LEVEL_SEEDS.values())
    assert all(b - a >= MAX_PLANTS for a, b in zip(ends, ends[1:], strict=False))
    assert main(["--n", str(MAX_PLANTS + 1)]) == 2
    assert main(["--vetoes", "0.5"]) == 2  # no veto-off baseline to pair against
    assert main(["--levels", "wild"]) == 2
