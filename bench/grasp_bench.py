"""The paper's Tables 2 and 3 on generated scenes, every grasp judged on simulator ground truth.

Each scene is rendered and perceived once; every planner configuration plans on that same
LeafScene (planning is deterministic given the scene), the classical baseline runs on the raw
pair, and `bench.judge` scores all of them against the GT. Seeds start at 50000: training uses
1000–1999 and the tests 9001–9010, so no benchmark scene was ever trained or tuned on.

    python -m bench.grasp_bench --n 100 --seed 50000 --model services/grasp/default_model \\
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
    GraspRecord,
    JudgeThresholds,
    MetricRules,
    aggregate,
    criteria_markdown,
    judge_record,
    paired_comparison,
    scene_oracle,
    truth_from_scene,
)
from services.grasp.config import GraspConfig
from shared.errors import BadInput

__all__ = ["Method", "METHODS", "TABLE2", "TABLE3", "PAPER_TABLE2", "PAPER_TABLE3", "run_bench", "render_markdown",
           "report_json", "run_from_args", "main"]

logger = logging.getLogger(__name__)

TRAINING_SEEDS = range(1000, 2000)
DENSE_SEED = 55000  # the crowded-canopy set (difficulty "dense"), reported apart from the mixed one
TEST_SEEDS = range(9001, 9011)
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
    for name, seeds in (("training", TRAINING_SEEDS), ("test", TEST_SEEDS)):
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
              thresholds: JudgeThresholds | None = None, rules: MetricRules | None = None,
              progress: bool = True) -> dict[str, Any]:
    """Render, perceive, plan with every method, judge; the whole report as a JSON-able dict.

    `n` mixed scenes (easy/medium/hard in turn) from `first_seed`, then `dense` crowded-canopy
    scenes from `dense_seed`, reported apart.
    """
    import cv2

    from bench.baseline import plan_baseline
    from services.grasp.planner import GraspPlanner
    from services.perception.pipeline import Perception
    from services.sim.scenes import generate_scene

    if n < 1 or dense < 0:
        raise BadInput("--n must be at least 1 and --dense at least 0")
    _check_seeds(first_seed, n)
    _check_seeds(dense_seed, dense)
    if dense and first_seed < dense_seed + dense and dense_seed < first_seed + n:
        raise BadInput(f"the dense seeds {dense_seed}–{dense_seed + dense - 1} overlap the mixed ones")
    plan_scenes: list[tuple[int, str | None]] = [(seed, None) for seed in range(first_seed, first_seed + n)]
    plan_scenes += [(seed, "dense") for seed in range(dense_seed, dense_seed + dense)]
    th, rl = thresholds or JudgeThresholds(), rules or MetricRules()
    cv2.setNumThreads(2)
    cnn = _load_cnn(model_dir)
    perception = Perception()
    planners = {m.key: GraspPlanner(m.config, cnn) for m in METHODS if m.config is not None}
    records: dict[str, list[GraspRecord]] = {m.key: [] for m in METHODS}
    scenes: list[dict[str, Any]] = []
    started = time.perf_counter()
    backends: tuple[str, str] = ("", "")
    for i, (seed, level) in enumerate(plan_scenes, start=1):
        t0 = time.perf_counter()
        scene = generate_scene(seed, level)
        truth = truth_from_scene(scene)
        oracle = scene_oracle(truth, th, rl)
        difficulty = scene.world.difficulty
        try:
            # The gantry reports the camera pose with every pair: the planner descends along the true vertical.
            leaf_scene = perception.perceive(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration,
                                             scene_id=scene.name, camera_pose=scene.camera_pose)
            backends = (leaf_scene.info.depth_backend, leaf_scene.info.segmentation_backend)
        except Exception:  # one broken scene must not void the run: it is every planner's "error"
            logger.exception("%s: perception failed", scene.name)
            leaf_scene = None
        row: dict[str, GraspRecord] = {}
        for key, planner in planners.items():
            try:
                plan = planner.plan(leaf_scene).plan if leaf_scene is not None else None
            except Exception:
                logger.exception("%s: %s planner failed", scene.name, key)
                plan = None
            g = plan.grasp if plan is not None else None
            row[key] = judge_record(truth, oracle, scene=scene.name, difficulty=difficulty,
                                    status=plan.status if plan is not None else "error",
                                    pixel=g.pixel if g else None, point_m=g.point_m if g else None,
                                    total_ms=plan.timing_ms.get("total") if plan else None,
                                    grasp_ms=plan.timing_ms.get("grasp") if plan else None,
                                    decided_by=plan.decided_by if plan else None, thresholds=th, rules=rl)
        base = plan_baseline(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration)
        row[BASELINE] = judge_record(truth, oracle, scene=scene.name, difficulty=difficulty, status=base.status,
                                     pixel=base.pixel, point_m=base.point_m, total_ms=base.timing_ms["total"],
                                     grasp_ms=base.timing_ms["grasp"], decided_by=BASELINE, thresholds=th, rules=rl)
        for key, rec in row.items():
            records[key].append(rec)
        scenes.append({"scene": scene.name, "seed": seed, "difficulty": difficulty, "leaves": len(scene.world.leaves),
                       "graspable": oracle.graspable, "best_leaf": oracle.best_leaf,
                       "perception_ms": leaf_scene.info.timing_ms.get("total") if leaf_scene else None,
                       "results": {k: _rounded(r.model_dump(exclude_defaults=True, exclude=_PER_SCENE))
                                   for k, r in row.items()}})
        if progress:
            shown = " ".join(f"{k}={_short(row[k])}" for k in TABLE2)
            print(f"[{i}/{len(plan_scenes)}] {scene.name} {difficulty:6s} {shown} ({time.perf_counter() - t0:.1f} s)",
                  file=sys.stderr, flush=True)
    return _report(records, scenes, n=n, first_seed=first_seed, dense=dense, dense_seed=dense_seed, cnn=cnn,
                   th=th, rl=rl, backends=backends, wall_s=time.perf_counter() - started)


def _subset(recs: list[GraspRecord], scenes: set[str]) -> list[GraspRecord]:
    return [r for r in recs if r.scene in scenes]


def _report(records: dict[str, list[GraspRecord]], scenes: list[dict[str, Any]], *, n: int, first_seed: int,
            dense: int, dense_seed: int, cnn: Any, th: JudgeThresholds, rl: MetricRules, backends: tuple[str, str],
            wall_s: float) -> dict[str, Any]:
    by_difficulty = {d: {s["scene"] for s in scenes if s["difficulty"] == d} for d in ("easy", "medium", "hard", "dense")}
    mixed = by_difficulty["easy"] | by_difficulty["medium"] | by_difficulty["hard"]
    dense_set = by_difficulty["dense"]
    compound = {r.scene for key in (BASELINE, "hybrid") for r in records[key]
                if r.status == "ok" and r.compound_leaf and r.scene in mixed}
    methods: dict[str, Any] = {}
    for m in METHODS:
        recs = records[m.key]
        breakdown = {d: aggregate(_subset(recs, s)).model_dump(include={"osr", "osr_n"}) for d, s in by_difficulty.items()}
        breakdown["compound"] = aggregate(_subset(recs, compound)).model_dump(include={"osr", "osr_n"})
        methods[m.key] = {
            "label": m.label,
            "config": None if m.config is None else m.config.model_dump(mode="json", include={"mode", "without", "cnn_cap"}),
            "metrics": aggregate(_subset(recs, mixed)).model_dump(mode="json"),
            "metrics_dense": aggregate(_subset(recs, dense_set)).model_dump(mode="json") if dense_set else None,
            "osr_by_subset": breakdown,
            "decided_by": dict(Counter(r.decided_by or "none" for r in _subset(recs, mixed))),
        }
    paired = {f"{a}_vs_{b}{suffix}": paired_comparison(_subset(records[a], subset), _subset(records[b], subset))
              for suffix, subset in (("", mixed), ("_dense", dense_set)) if subset
              for a, b in (("hybrid", "geometric"), ("hybrid", BASELINE))}
    return {
        "meta": {
            "n": n, "first_seed": first_seed, "seeds": [first_seed, first_seed + n - 1],
            "dense": dense, "dense_seeds": [dense_seed, dense_seed + dense - 1] if dense else None,
            "difficulty_counts": {d: len(s) for d, s in by_difficulty.items()},
            "compound_scenes": len(compound),
            "ungraspable_scenes": sum(not s["graspable"] for s in scenes if s["scene"] in mixed),
            "model_version": cnn.version, "model_dir": str(cnn.model_dir),
            "perception": {"depth": backends[0], "segmentation": backends[1]},
            "git_commit": _git_commit(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "wall_s": round(wall_s, 1), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "thresholds": th.model_dump(), "rules": rl.model_dump(mode="json"),
        },
        "methods": methods,
        "paired": paired,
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


def render_markdown(report: dict[str, Any]) -> str:
    """Tables 2 and 3 next to the paper's numbers, breakdowns, failures and the judge's criteria."""
    meta, methods = report["meta"], report["methods"]
    out = [f"## Grasp benchmark: {meta['n']} generated scenes (seeds {meta['seeds'][0]}–{meta['seeds'][1]}; "
           f"easy/medium/hard {meta['difficulty_counts']['easy']}/{meta['difficulty_counts']['medium']}/"
           f"{meta['difficulty_counts']['hard']}), model {meta['model_version']}, perception "
           f"{meta['perception']['depth']} + {meta['perception']['segmentation']}",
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
        out += ["", f"### Table 2 on the crowded-canopy set: {meta['dense']} scenes (difficulty dense, seeds "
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
    out += ["", f"### Failures by judge reason, mixed set ({meta['ungraspable_scenes']} scenes have no graspable point; a "
            "refusal there is correct and left out of OSR)", "",
            "| Method | " + " | ".join(reasons) + " | correct refusals | decided by |",
            "|" + "---|" * (len(reasons) + 3)]
    for m in METHODS:
        entry = methods[m.key]
        f = entry["metrics"]["failures"]
        decided = ", ".join(f"{k} {v}" for k, v in sorted(entry["decided_by"].items()))
        out.append(f"| {entry['label']} | " + " | ".join(str(f.get(r, 0)) for r in reasons)
                   + f" | {entry['metrics']['correct_refusals']} | {decided} |")
    out += ["", "### BENCHMARKS: how a grasp is judged", "", criteria_markdown(
        JudgeThresholds(**meta["thresholds"]), MetricRules(**meta["rules"])), "", METRICS_MD]
    return "\n".join(out) + "\n"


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
                       progress=not args.quiet)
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
