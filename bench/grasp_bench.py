"""The paper's Tables 2 and 3 on generated scenes, every grasp judged on simulator ground truth.

Each scene is rendered and perceived once; every planner configuration plans on that same
LeafScene (planning is deterministic given the scene), the classical baseline runs on the raw
pair, and `bench.judge` scores all of them against the GT twice: by the grasp physics along the
true vertical (the truth, what the tables show) and by the old image judge (beside it, so the
change of yardstick is visible). Scenes come in named sets (`bench.seeds.BENCH_SETS`: mixed,
crowded, compound, tilted-without-pose), each with the plain baseline and paired tests; their
seeds are disjoint from training, test and validation seeds (`bench.seeds`).

    python -m bench.grasp_bench --n 100 --seed 50000 --dense 30 --model services/grasp/default_model \\
        --out bench/results/grasp.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.grasp_bench_options import add_arguments
from bench.judge import (
    FAILURE_REASONS,
    JUDGE_MODES,
    GraspRecord,
    JudgeMode,
    JudgeThresholds,
    MetricRules,
    aggregate,
    criteria_markdown,
    judge_record,
    paired_comparison,
    physics_truth_from_scene,
    scene_oracle,
    truth_from_scene,
)
from bench.seeds import BENCH_SETS, RESERVED_SEEDS
from services.grasp.config import GraspConfig
from services.sim.grasp_physics import EndEffector
from shared.errors import BadInput
from shared.progress import progress_bar

__all__ = ["Method", "METHODS", "TABLE2", "TABLE3", "PAPER_TABLE2", "PAPER_TABLE3", "run_bench", "render_markdown",
           "report_json", "run_from_args", "main"]

logger = logging.getLogger(__name__)

DENSE_SEED = BENCH_SETS["crowded"].seeds.start  # the crowded set, reported apart
BASELINE = "baseline"


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    config: GraspConfig | None  # None: the classical baseline (bench/baseline.py)


def _hybrid(**update: Any) -> GraspConfig:
    return GraspConfig(mode="hybrid", **update)


METHODS: tuple[Method, ...] = (
    Method("geometric", "Geometric-Only", GraspConfig(mode="geometric")),
    Method("neural", "Neural-Only", GraspConfig(mode="neural")),
    Method("static", "Static-Hybrid (70/30)", GraspConfig(mode="static")),
    Method("hybrid", "Our Approach (hybrid)", _hybrid()),
    Method(BASELINE, "Plain classical (SGBM + ExG + DT)", None),
    *(Method(f"without-{term}", f"w/o {term.capitalize()}", _hybrid(without=frozenset({term})))
      for term in ("clutter", "distance", "visibility", "flatness", "approach", "edge")),
    Method("cap-5", "CNN Weight Cap 5 %", _hybrid(cnn_cap=0.05)),
    Method("cap-50", "CNN Weight Cap 50 %", _hybrid(cnn_cap=0.5)),
    Method("cap-100", "CNN Weight Cap 100 %", _hybrid(cnn_cap=1.0)),
    Method("fixed", "Fixed Weighting (30/70)", _hybrid(without=frozenset({"confidence_weighting"}))),
)
TABLE2 = ("geometric", "neural", "static", "hybrid", BASELINE)
TABLE3 = ("hybrid", *(m.key for m in METHODS[5:]))

# Paper values: Table 2 (GPA mm, FAS %, ECH %, PT ms, OSR %) and Table 3 (GPA, FAS, ECH, OSR).
PAPER_TABLE2: dict[str, tuple[float, float, float, float, float]] = {
    "geometric": (7.8, 79.3, 61.5, 149.4, 75.3),
    "neural": (9.2, 73.8, 52.7, 142.6, 60.2),
    "static": (6.1, 85.2, 69.8, 157.2, 79.8),
    "hybrid": (4.2, 92.6, 83.4, 158.7, 88.0),
}
PAPER_TABLE3: dict[str, tuple[float, float, float, float]] = {
    "hybrid": (4.2, 92.6, 83.4, 88.0),
    "without-clutter": (8.7, 72.3, 55.9, 62.3),
    "without-distance": (7.1, 81.5, 68.2, 71.7),
    "without-visibility": (6.8, 84.7, 71.3, 75.2),
    "without-flatness": (7.9, 79.3, 63.8, 70.5),
    "without-approach": (9.8, 68.4, 51.2, 58.7),
    "without-edge": (8.3, 76.5, 61.3, 66.8),
    "cap-5": (5.3, 87.9, 76.5, 80.2),
    "cap-50": (5.0, 88.3, 77.1, 81.7),
    "cap-100": (8.7, 75.6, 61.9, 65.3),
    "fixed": (6.5, 82.4, 70.1, 73.9),
}


def _check_seeds(first: int, n: int) -> None:
    used = range(first, first + n)
    for name, seeds in RESERVED_SEEDS.items():
        if used.start < seeds.stop and seeds.start < used.stop:
            raise BadInput(f"seeds {used.start}–{used.stop - 1} overlap the {name} seeds "
                           f"{seeds.start}–{seeds.stop - 1}; benchmark on unseen scenes (default --seed 50000)")


def _load_cnn(model_dir: Path) -> Any:
    from services.grasp.cnn import GraspCNN
    from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME

    if not (model_dir / MODEL_FILENAME).is_file() or not (model_dir / MANIFEST_FILENAME).is_file():
        raise BadInput(f"no GraspPointCNN model in {model_dir} ({MODEL_FILENAME} + {MANIFEST_FILENAME}); "
                       "train one with `leafgrasp train --out DIR` and pass --model DIR")
    cnn = GraspCNN(model_dir)
    cnn.canary()
    return cnn


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent, check=False)
    except OSError:
        return None
    return out.stdout.strip() or None


def _short(rec: GraspRecord) -> str:
    return "ok" if rec.success else (rec.reason or "?")


_PER_SCENE = {"scene", "difficulty", "graspable_scene"}  # already in the scene's own entry


def _rounded(value: Any) -> Any:
    """Floats to 4 decimals (0.1 mm for metres) so the per-scene JSON stays small and diffable."""
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_rounded(v) for v in value]
    return value


def run_bench(n: int, first_seed: int, model_dir: Path, *, dense: int = 0, dense_seed: int = DENSE_SEED,
              compound: int = 0, compound_seed: int | None = None, tilted: int = 0, tilted_seed: int | None = None,
              thresholds: JudgeThresholds | None = None, rules: MetricRules | None = None,
              end_effector: EndEffector | None = None, progress: bool = True,
              segmentation: str | None = None) -> dict[str, Any]:
    """Render, perceive, plan with every method, judge under both judges; the report as a JSON-able dict.

    `n` mixed scenes from `first_seed`, `dense` crowded ones from `dense_seed`, `compound` and
    `tilted` (without a reported camera pose) from their sets' first seeds unless given;
    `segmentation` names a segmentation backend other than perception's default.
    """
    import cv2

    from bench.baseline import plan_baseline
    from services.grasp.planner import GraspPlanner
    from services.perception.pipeline import Perception, PerceptionConfig
    from services.sim.scenes import generate_scene

    if n < 1 or min(dense, compound, tilted) < 0:
        raise BadInput("--n must be at least 1 and --dense, --compound, --tilted at least 0")
    wanted = {"mixed": (first_seed, n), "crowded": (dense_seed, dense),
              "compound": (BENCH_SETS["compound"].seeds.start if compound_seed is None else compound_seed, compound),
              "tilted-without-pose": (BENCH_SETS["tilted-without-pose"].seeds.start if tilted_seed is None
                                      else tilted_seed, tilted)}
    wanted = {k: v for k, v in wanted.items() if v[1] > 0}
    for first, count in wanted.values():
        _check_seeds(first, count)
    spans = sorted((first, first + count, name) for name, (first, count) in wanted.items())
    for k, (a0, a1, a) in enumerate(spans):
        for b0, b1, b in spans[k + 1:]:
            if b0 < a1 and a0 < b1:
                raise BadInput(f"the {b} seeds {b0}–{b1 - 1} overlap the {a} ones {a0}–{a1 - 1}")
    plan_scenes = [(name, seed) for name, (first, count) in wanted.items() for seed in range(first, first + count)]
    th, rl, ee = thresholds or JudgeThresholds(), rules or MetricRules(), end_effector or EndEffector()
    cv2.setNumThreads(2)
    cnn = _load_cnn(model_dir)
    perception_config = PerceptionConfig()
    if segmentation is not None:
        perception_config.segmentation.backend = segmentation
    perception = Perception(perception_config)
    planners = {m.key: GraspPlanner(m.config, cnn) for m in METHODS if m.config is not None}
    records: dict[JudgeMode, dict[str, list[GraspRecord]]] = {mode: {m.key: [] for m in METHODS} for mode in JUDGE_MODES}
    scenes: list[dict[str, Any]] = []
    started = time.perf_counter()
    backends: tuple[str, str] = ("", "")
    bar = progress_bar(len(plan_scenes), "bench") if progress else None
    for i, (set_name, seed) in enumerate(plan_scenes, start=1):
        t0 = time.perf_counter()
        spec = BENCH_SETS[set_name]
        scene = generate_scene(seed, spec.difficulty)
        truth = truth_from_scene(scene)
        physics = physics_truth_from_scene(scene, ee)
        oracles = {"image": scene_oracle(truth, th, rl), "physics": scene_oracle(truth, th, rl, physics=physics)}
        difficulty = scene.world.difficulty
        try:
            # The gantry reports the camera pose with every pair (the planner descends along the true
            # vertical), except in the tilted-without-pose set.
            leaf_scene = perception.perceive(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration,
                                             scene_id=scene.name,
                                             camera_pose=scene.camera_pose if spec.camera_pose_reported else None)
            backends = (leaf_scene.info.depth_backend, leaf_scene.info.segmentation_backend)
        except Exception:  # one broken scene must not void the run: it is every planner's "error"
            logger.exception("%s: perception failed", scene.name)
            leaf_scene = None
        plans: dict[str, dict[str, Any]] = {}
        for key, planner in planners.items():
            try:
                plan = planner.plan(leaf_scene).plan if leaf_scene is not None else None
            except Exception:
                logger.exception("%s: %s planner failed", scene.name, key)
                plan = None
            g = plan.grasp if plan is not None else None
            plans[key] = dict(status=plan.status if plan is not None else "error",
                              pixel=g.pixel if g else None, point_m=g.point_m if g else None,
                              leaf_axis_rad=g.leaf_axis_rad if g else 0.0,
                              total_ms=plan.timing_ms.get("total") if plan else None,
                              grasp_ms=plan.timing_ms.get("grasp") if plan else None,
                              decided_by=plan.decided_by if plan else None)
        base = plan_baseline(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration)
        plans[BASELINE] = dict(status=base.status, pixel=base.pixel, point_m=base.point_m, leaf_axis_rad=0.0,
                               total_ms=base.timing_ms["total"], grasp_ms=base.timing_ms["grasp"], decided_by=BASELINE)
        rows: dict[str, dict[str, GraspRecord]] = {}
        for mode in JUDGE_MODES:
            rows[mode] = {key: judge_record(truth, oracles[mode], scene=scene.name, difficulty=difficulty,
                                            thresholds=th, rules=rl, physics=physics if mode == "physics" else None,
                                            **plan_args)
                          for key, plan_args in plans.items()}
            for key, rec in rows[mode].items():
                records[mode][key].append(rec)
        scenes.append({"scene": scene.name, "seed": seed, "set": set_name, "difficulty": difficulty,
                       "leaves": len(scene.world.leaves), "graspable": oracles["physics"].graspable,
                       "graspable_image": oracles["image"].graspable, "best_leaf": oracles["physics"].best_leaf,
                       "perception_ms": leaf_scene.info.timing_ms.get("total") if leaf_scene else None,
                       "results": {k: _rounded(r.model_dump(exclude_defaults=True, exclude=_PER_SCENE))
                                   for k, r in rows["physics"].items()},
                       "image_judge": {k: _short(r) for k, r in rows["image"].items()}})
        if progress:
            shown = " ".join(f"{k}={_short(rows['physics'][k])}/{_short(rows['image'][k])}" for k in TABLE2)
            assert bar is not None
            bar.write(f"[{i}/{len(plan_scenes)}] {scene.name} {set_name} {difficulty:6s} {shown} (physics/image; "
                      f"{time.perf_counter() - t0:.1f} s)", file=sys.stderr)
            bar.update(1)
    if bar is not None:
        bar.close()
    return _report(records, scenes, n=n, first_seed=first_seed, dense=dense, dense_seed=dense_seed,
                   wanted=wanted, cnn=cnn, th=th, rl=rl, ee=ee, backends=backends,
                   wall_s=time.perf_counter() - started)


def _subset(recs: list[GraspRecord], scenes: set[str]) -> list[GraspRecord]:
    return [r for r in recs if r.scene in scenes]


_PAIRS = (("hybrid", "geometric"), ("hybrid", BASELINE))
_SET_SUFFIX = {"mixed": "", "crowded": "_dense", "compound": "_compound", "tilted-without-pose": "_tilted"}


def _report(records: dict[JudgeMode, dict[str, list[GraspRecord]]], scenes: list[dict[str, Any]], *, n: int,
            first_seed: int, dense: int, dense_seed: int, wanted: dict[str, tuple[int, int]], cnn: Any,
            th: JudgeThresholds, rl: MetricRules, ee: EndEffector, backends: tuple[str, str],
            wall_s: float) -> dict[str, Any]:
    by_set = {name: {s["scene"] for s in scenes if s["set"] == name} for name in wanted}
    mixed = by_set.get("mixed", set())
    by_difficulty = {d: {s["scene"] for s in scenes if s["difficulty"] == d and s["scene"] in mixed}
                     for d in ("easy", "medium", "hard")}
    by_difficulty["dense"] = by_set.get("crowded", set())
    phys = records["physics"]
    compound = {r.scene for key in (BASELINE, "hybrid") for r in phys[key]
                if r.status == "ok" and r.compound_leaf and r.scene in mixed}
    methods: dict[str, Any] = {}
    for m in METHODS:
        recs = phys[m.key]
        breakdown = {d: aggregate(_subset(recs, s)).model_dump(include={"osr", "osr_n"}) for d, s in by_difficulty.items()}
        breakdown["compound"] = aggregate(_subset(recs, compound)).model_dump(include={"osr", "osr_n"})
        sets = {name: {mode: aggregate(_subset(records[mode][m.key], subset)).model_dump(mode="json")
                       for mode in JUDGE_MODES} for name, subset in by_set.items()}
        methods[m.key] = {
            "label": m.label,
            "config": None if m.config is None else m.config.model_dump(
                mode="json", include={"mode", "without", "cnn_cap", "cnn_leaf_veto"}),
            "metrics": sets["mixed"]["physics"],
            "metrics_image": sets["mixed"]["image"],
            "metrics_dense": sets["crowded"]["physics"] if "crowded" in sets else None,
            "sets": sets,
            "osr_by_subset": breakdown,
            "decided_by": dict(Counter(r.decided_by or "none" for r in _subset(recs, mixed))),
        }
    paired = {f"{a}_vs_{b}{_SET_SUFFIX[name]}": paired_comparison(_subset(phys[a], subset), _subset(phys[b], subset))
              for name, subset in by_set.items() for a, b in _PAIRS}
    paired_image = {f"{a}_vs_{b}{_SET_SUFFIX[name]}": paired_comparison(_subset(records["image"][a], subset),
                                                                        _subset(records["image"][b], subset))
                    for name, subset in by_set.items() for a, b in _PAIRS}
    return {
        "meta": {
            "n": n, "first_seed": first_seed, "seeds": [first_seed, first_seed + n - 1],
            "dense": dense, "dense_seeds": [dense_seed, dense_seed + dense - 1] if dense else None,
            "sets": {name: {"difficulty": BENCH_SETS[name].difficulty or "easy/medium/hard",
                            "seeds": [first, first + count - 1], "n": count,
                            "camera_pose_reported": BENCH_SETS[name].camera_pose_reported,
                            "about": BENCH_SETS[name].about} for name, (first, count) in wanted.items()},
            "difficulty_counts": {d: len(s) for d, s in by_difficulty.items()},
            "compound_scenes": len(compound),
            "ungraspable_scenes": sum(not s["graspable"] for s in scenes if s["scene"] in mixed),
            "model_version": cnn.version, "model_dir": str(cnn.model_dir),
            "perception": {"depth": backends[0], "segmentation": backends[1]},
            "git_commit": _git_commit(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "wall_s": round(wall_s, 1), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "thresholds": th.model_dump(), "rules": rl.model_dump(mode="json"),
            "end_effector": {k: v[0] for k, v in ee.thresholds().items()},
        },
        "methods": methods,
        "paired": paired,
        "paired_image": paired_image,
        "paper": {"table2": PAPER_TABLE2, "table3": PAPER_TABLE3},
        "scenes": scenes,
    }


def _f(value: float | None, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _cell(value: float | None, paper: float | None) -> str:
    return _f(value) if paper is None else f"{_f(value)} ({paper:g})"


def _osr_cell(m: dict[str, Any], paper: float | None) -> str:
    ci = m["osr_ci"]
    interval = f" [{ci[0]:.0f}–{ci[1]:.0f}]" if ci else ""
    return f"{_cell(m['osr'], paper)}{interval}"


def _leaf_veto(methods: dict[str, Any]) -> str:
    veto = (methods.get("hybrid", {}).get("config") or {}).get("cnn_leaf_veto")
    return "unrecorded" if veto is None else ("off" if veto == 0 else f"{veto:g}")


def render_markdown(report: dict[str, Any]) -> str:
    """Tables 2 and 3 next to the paper's numbers, breakdowns, failures and the judge's criteria."""
    meta, methods = report["meta"], report["methods"]
    out = [f"## Grasp benchmark: {meta['n']} generated scenes (seeds {meta['seeds'][0]}–{meta['seeds'][1]}; "
           f"easy/medium/hard {meta['difficulty_counts']['easy']}/{meta['difficulty_counts']['medium']}/"
           f"{meta['difficulty_counts']['hard']}), model {meta['model_version']}, perception "
           f"{meta['perception']['depth']} + {meta['perception']['segmentation']}, hybrid leaf veto "
           f"{_leaf_veto(methods)}",
           "", "Each cell: ours (paper). OSR with a 95 % bootstrap interval over scenes. ECH n = scenes in the "
           "edge-case subset for that method. PT = median `timing_ms.total` (decoded pair → grasp); "
           "grasp = median `timing_ms.grasp`.", "",
           "### Table 2: methods", "",
           "| Method | GPA (mm) ↓ | FAS (%) ↑ | ECH (%) ↑ | ECH n | PT (ms) ↓ | grasp (ms) | OSR (%) ↑ |",
           "|---|---|---|---|---|---|---|---|"]
    for key in TABLE2:
        m, p = methods[key]["metrics"], PAPER_TABLE2.get(key)
        out.append(f"| {methods[key]['label']} | {_cell(m['gpa_mm'], p and p[0])} | {_cell(m['fas'], p and p[1])} | "
                   f"{_cell(m['ech'], p and p[2])} | {m['ech_n']} | {_cell(m['pt_ms'], p and p[3])} | "
                   f"{_f(m['grasp_ms'])} | {_osr_cell(m, p and p[4])} |")
    if meta.get("dense"):
        out += ["", f"### Table 2 on the crowded set: {meta['dense']} scenes (difficulty {BENCH_SETS['crowded'].difficulty}, seeds "
                f"{meta['dense_seeds'][0]}–{meta['dense_seeds'][1]})", "",
                "| Method | GPA (mm) ↓ | FAS (%) ↑ | ECH (%) ↑ | ECH n | PT (ms) ↓ | grasp (ms) | OSR (%) ↑ |",
                "|---|---|---|---|---|---|---|---|"]
        for key in TABLE2:
            m = methods[key]["metrics_dense"]
            out.append(f"| {methods[key]['label']} | {_f(m['gpa_mm'])} | {_f(m['fas'])} | {_f(m['ech'])} | "
                       f"{m['ech_n']} | {_f(m['pt_ms'])} | {_f(m['grasp_ms'])} | {_osr_cell(m, None)} |")
    subsets = ("easy", "medium", "hard", "compound", *(("dense",) if meta.get("dense") else ()))
    out += ["", "### OSR by subset (%, n)", "",
            f"| Method | easy | medium | hard | compound leaves ({meta['compound_scenes']} scenes) |"
            + (" crowded canopy (extra set) |" if meta.get("dense") else ""),
            "|---|---|---|---|---|" + ("---|" if meta.get("dense") else "")]
    for key in TABLE2:
        sub = methods[key]["osr_by_subset"]
        cells = " | ".join(f"{_f(sub[d]['osr'])} ({sub[d]['osr_n']})" for d in subsets)
        out.append(f"| {methods[key]['label']} | {cells} |")
    out += ["", "### Table 3: ablations (hybrid, one change each)", "",
            "| Configuration | GPA (mm) ↓ | FAS (%) ↑ | ECH (%) ↑ | ECH n | PT (ms) | grasp (ms) | OSR (%) ↑ |",
            "|---|---|---|---|---|---|---|---|"]
    for key in TABLE3:
        m, q = methods[key]["metrics"], PAPER_TABLE3.get(key)
        label = "Complete System" if key == "hybrid" else methods[key]["label"]
        out.append(f"| {label} | {_cell(m['gpa_mm'], q and q[0])} | {_cell(m['fas'], q and q[1])} | "
                   f"{_cell(m['ech'], q and q[2])} | {m['ech_n']} | {_f(m['pt_ms'])} | {_f(m['grasp_ms'])} | "
                   f"{_osr_cell(m, q and q[3])} |")
    out += ["", "### Paired comparisons (scenes)", "",
            "| A vs B | A wins | B wins | both succeed | both fail | exact McNemar p |", "|---|---|---|---|---|---|"]
    for name, pc in report["paired"].items():
        a, b = name.removesuffix("_dense").split("_vs_")
        b += " (crowded canopy)" if name.endswith("_dense") else ""
        out.append(f"| {a} vs {b} | {pc['wins']} | {pc['losses']} | {pc['both_succeed']} | {pc['both_fail']} | "
                   f"{pc['mcnemar_p']:.3g} |")
    reasons = (*FAILURE_REASONS, "no_target", "error")
    out += ["", f"### Failures by rule, mixed set, physics judge ({meta['ungraspable_scenes']} scenes have no "
            "graspable point; a refusal there is correct and left out of OSR)", "",
            "| Method | " + " | ".join(reasons) + " | correct refusals | decided by |",
            "|" + "---|" * (len(reasons) + 3)]
    for m in METHODS:
        entry = methods[m.key]
        f = entry["metrics"]["failures"]
        decided = ", ".join(f"{k} {v}" for k, v in sorted(entry["decided_by"].items()))
        out.append(f"| {entry['label']} | " + " | ".join(str(f.get(r, 0)) for r in reasons)
                   + f" | {entry['metrics']['correct_refusals']} | {decided} |")
    out += _sets_markdown(report, reasons)
    out += ["", "### BENCHMARKS: how a grasp is judged (the old image judge's thresholds)", "", criteria_markdown(
        JudgeThresholds(**meta["thresholds"]), MetricRules(**meta["rules"])), "", METRICS_MD]
    return "\n".join(out) + "\n"


def _sets_markdown(report: dict[str, Any], reasons: tuple[str, ...]) -> list[str]:
    """Every set under the physics judge beside the old image judge: OSR, paired tests, failures by rule."""
    meta, methods = report["meta"], report["methods"]
    sets = list(meta["sets"])
    out = ["", "### Scene sets: OSR (%) under the physics judge | the old image judge (n)", "",
           "| set | difficulty | seeds | pose reported | " + " | ".join(methods[k]["label"] for k in TABLE2) + " |",
           "|" + "---|" * (4 + len(TABLE2))]
    for name in sets:
        info = meta["sets"][name]
        cells = []
        for key in TABLE2:
            ph, im = (methods[key]["sets"][name][mode] for mode in ("physics", "image"))
            cells.append(f"{_f(ph['osr'])} \\| {_f(im['osr'])} ({ph['osr_n']})")
        out.append(f"| {name} | {info['difficulty']} | {info['seeds'][0]}–{info['seeds'][1]} | "
                   f"{'yes' if info['camera_pose_reported'] else 'no'} | " + " | ".join(cells) + " |")
    out += ["", "### Paired tests per set (exact McNemar; physics judge, then the old image judge)", "",
            "| set | A vs B | judge | A wins | B wins | both succeed | both fail | p |", "|---|---|---|---|---|---|---|---|"]
    for name in sets:
        for a, b in _PAIRS:
            key = f"{a}_vs_{b}{_SET_SUFFIX[name]}"
            for judge, table in (("physics", report["paired"]), ("image", report["paired_image"])):
                pc = table[key]
                out.append(f"| {name} | {a} vs {b} | {judge} | {pc['wins']} | {pc['losses']} | {pc['both_succeed']} | "
                           f"{pc['both_fail']} | {pc['mcnemar_p']:.3g} |")
    out += ["", "### Failures by rule, every method and set (physics judge / old image judge)", "",
            "| Method | set | " + " | ".join(reasons) + " |", "|" + "---|" * (len(reasons) + 2)]
    for m in METHODS:
        for name in sets:
            ph, im = (methods[m.key]["sets"][name][mode]["failures"] for mode in ("physics", "image"))
            out.append(f"| {methods[m.key]['label']} | {name} | "
                       + " | ".join(f"{ph.get(r, 0)} / {im.get(r, 0)}" for r in reasons) + " |")
    out += ["", "Physics thresholds, from the end effector (`services.sim.grasp_physics.EndEffector`):", ""]
    for name, (value, why) in EndEffector().thresholds().items():
        out.append(f"- `{name}` = {meta['end_effector'].get(name, value):g}: {why}")
    return out


METRICS_MD = """Metrics (GT only, never perception output):

- **OSR**: share of scenes whose grasp the judge accepts. A refusal (`no_target`, `error`) is a failure unless
  the judge finds no graspable point anywhere in the scene; those correct refusals are left out and counted apart.
- **GPA**: mean 3D distance (mm) from the planned point (camera frame, as sent to the robot) to the expert point of
  the chosen GT leaf (the GT leaf at the pixel, else the nearest one). Expert point: among the leaf's visible points
  that pass the judge, the one on the midrib (midrib_mm ≤ band) where the leaf is widest (max edge_mm); if no midrib
  point passes, the passing point nearest the midrib; if none passes, the widest midrib point.
- **FAS**: share of issued grasps with GT midrib_mm ≤ 5 and edge_mm ≥ 10 at the pixel (the paper's 5 mm / 10 mm).
- **ECH**: OSR over the scenes whose chosen GT leaf (for a refusal: the judge's best leaf, the graspable leaf with the
  widest expert point) is an edge case: heavily occluded (visible pixels < 60 % of the pixels it covers when rendered
  alone), irregular (a compound-leaf leaflet, or lanceolate), or non-standard orientation (median GT normal tilt
  against the vertical > 30°).
- **PT**: median `timing_ms.total`, decoded stereo pair → chosen grasp (perception + grasp; perception runs once per
  scene and is shared by every planner configuration). The baseline's is its own end-to-end time.
"""


def report_json(report: dict[str, Any]) -> str:
    """The report as JSON: the summary indented, then one compact line per scene (small, diffable)."""
    head = json.dumps({k: v for k, v in report.items() if k != "scenes"}, indent=1)
    lines = ",\n  ".join(json.dumps(s, separators=(",", ":"), ensure_ascii=False) for s in report.get("scenes", []))
    return f'{head[:-2]},\n "scenes": [\n  {lines}\n ]\n}}\n'


def run_from_args(args: argparse.Namespace) -> int:
    report = run_bench(args.n, args.seed, args.model, dense=args.dense, dense_seed=args.dense_seed,
                       compound=args.compound, compound_seed=args.compound_seed, tilted=args.tilted,
                       tilted_seed=args.tilted_seed, progress=not args.quiet, segmentation=args.segmentation)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report_json(report))
    sys.stdout.write(render_markdown(report))
    print(f"wrote {args.out} ({report['meta']['wall_s']:.0f} s)", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.grasp_bench", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run_from_args(args)
    except BadInput as exc:
        print(f"grasp_bench: error: {exc.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
