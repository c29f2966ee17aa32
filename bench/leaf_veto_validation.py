"""Choosing the grasp service's learned leaf veto (`GraspConfig.cnn_leaf_veto`, issue 11) on
validation plants only, and saying where hybrid, neural-only and geometric choose differently.

Each plant (compound, crowded, the mixed easy/medium/hard level and tilted-without-pose, seeds in
`bench.seeds.LEAF_VETO_VALIDATION_SEEDS`, never a benchmark, held-out, gate or fleet plant) is
rendered at half resolution (the learning bench's scale), perceived once, planned with geometric,
neural-only and hybrid at every veto threshold with the shipped default model, and each plan is
executed by the grasp physics (`services.trainer.fleet_gate.execute`, the code the learning bench
and the release gate judge with). Every hybrid is paired against geometric and against the veto
off on the same plants (wins:losses, exact McNemar p).

    python -m bench.leaf_veto_validation --n 60 --cache /tmp/veto/worlds --out bench/results/leaf_veto.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.learning_bench import DEFAULT_MODEL, SCALE, _ci, _mcnemar, _pct
from bench.seeds import LEAF_VETO_VALIDATION_SEEDS

__all__ = ["LEVEL_SEEDS", "main", "plan_world"]

LEVELS = ("compound", "crowded", "mixed", "tilted-without-pose")
# Each level's first seed, 300 apart (mixed is easy/medium/hard by seed); at most MAX_PLANTS a level.
LEVEL_SEEDS = {lvl: LEAF_VETO_VALIDATION_SEEDS.start + 300 * k for k, lvl in enumerate(LEVELS)}
MAX_PLANTS = 100
# The scene generator's difficulty for each level, and whether the camera reports its pose
# (bench.seeds.BENCH_SETS: the tilted set reports none, the planner finds the vertical itself).
_GENERATOR = {"compound": ("compound", True), "crowded": ("crowded", True), "mixed": (None, True),
              "tilted-without-pose": ("tilted_nopose", False)}
DEFAULT_VETOES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.7)

_WORKER: dict[str, Any] = {}


def _init(threads: int) -> None:
    import cv2

    from services.grasp.cnn import GraspCNN
    from services.perception.pipeline import Perception

    cv2.setNumThreads(threads)
    _WORKER["perception"] = Perception()
    _WORKER["cnn"] = GraspCNN(DEFAULT_MODEL)


def _world(seed: int, level: str, cache: Path | None) -> Any:
    """The plant as perception saw it plus its physics (a GateWorld), from `cache` when made before."""
    from services.sim.scenes import DEFAULT_CALIBRATION
    from services.trainer.fleet_gate import make_world

    difficulty, pose_reported = _GENERATOR[level]
    return make_world(seed, _WORKER["perception"], DEFAULT_CALIBRATION.scaled(SCALE), cache, level=level,
                      difficulty=difficulty, pose_reported=pose_reported)


def _key(veto: float) -> str:
    return "hybrid" if veto == 0 else f"hybrid-veto-{veto:g}"


def plan_world(world: Any, cnn: Any, vetoes: Sequence[float]) -> dict[str, dict[str, Any]]:
    """Every method's plan of one world, executed by the grasp physics: success, the physics'
    reason, the leaf and pixel chosen, the chosen point's S_ML, whether a leaf was vetoed."""
    from services.grasp.config import GraspConfig
    from services.grasp.planner import GraspPlanner
    from services.trainer.fleet_gate import execute

    configs = {"geometric": GraspConfig(mode="geometric"), "neural": GraspConfig(mode="neural"),
               **{_key(v): GraspConfig(mode="hybrid", cnn_leaf_veto=v) for v in vetoes}}
    out: dict[str, dict[str, Any]] = {}
    for name, cfg in configs.items():
        ok, reason, result = execute(world, GraspPlanner(cfg, None if name == "geometric" else cnn))
        g = result.plan.grasp
        out[name] = {"success": bool(ok), "reason": reason, "leaf": result.plan.leaf_id,
                     "pixel": None if g is None else [round(g.pixel[0]), round(g.pixel[1])],
                     "s_ml": None if g is None or g.scores.cnn is None else round(float(g.scores.cnn), 4),
                     "vetoed": "CNN predicts failure" in (result.plan.reason or "")}
    return out


def _job(seed: int, level: str, cache: Path | None, vetoes: Sequence[float]) -> dict[str, Any]:
    t0 = time.perf_counter()
    world = _world(seed, level, cache)
    t1 = time.perf_counter()
    plans = plan_world(world, _WORKER["cnn"], vetoes)
    return {"seed": seed, "level": level, "plant": world.name, "plans": plans,
            "world_s": t1 - t0, "plan_s": time.perf_counter() - t1}


def _differs(a: dict[str, Any], b: dict[str, Any]) -> str:
    if a["leaf"] != b["leaf"]:
        return "leaf"
    return "point" if a["pixel"] != b["pixel"] else "same"


def summarise(rows: Sequence[dict[str, Any]], vetoes: Sequence[float]) -> dict[str, Any]:
    """Per level and over all: success of every method, each hybrid paired against geometric and
    against the veto off, and where two methods choose differently (leaf / point) who wins there."""
    methods = ["geometric", "neural", *(_key(v) for v in vetoes)]
    out: dict[str, Any] = {}
    for level in (*LEVELS, "all"):
        sub = [r for r in rows if level == "all" or r["level"] == level]
        if not sub:
            continue
        ok = {m: [r["plans"][m]["success"] for r in sub] for m in methods}
        entry: dict[str, Any] = {"n": len(sub), "methods": {}}
        for m in methods:
            entry["methods"][m] = {
                "success": _pct(ok[m]), "ci": _ci(ok[m]), "vs_geometric": _mcnemar(ok[m], ok["geometric"]),
                "vs_veto_off": _mcnemar(ok[m], ok["hybrid"]),
                "vetoed": sum(r["plans"][m]["vetoed"] for r in sub),
                "failures": dict(Counter(r["plans"][m]["reason"] for r in sub if not r["plans"][m]["success"]))}
        pairs = {}
        for a, b in [("hybrid", "geometric"), ("neural", "geometric"), ("neural", "hybrid"),
                     *((_key(v), "geometric") for v in vetoes if v > 0), *((_key(v), "hybrid") for v in vetoes if v > 0),
                     *(("neural", _key(v)) for v in vetoes if v > 0)]:
            cell: dict[str, Any] = {}
            for kind in ("leaf", "point"):
                where = [r for r in sub if _differs(r["plans"][a], r["plans"][b]) == kind]
                wins = sum(r["plans"][a]["success"] and not r["plans"][b]["success"] for r in where)
                losses = sum(r["plans"][b]["success"] and not r["plans"][a]["success"] for r in where)
                cell[kind] = {"plans": len(where), "wins": wins, "losses": losses,
                              "both_ok": sum(r["plans"][a]["success"] and r["plans"][b]["success"] for r in where)}
            pairs[f"{a} vs {b}"] = cell
        entry["differences"] = pairs
        out[level] = entry
    return out


def render_markdown(report: dict[str, Any]) -> str:
    s, vetoes = report["summary"], report["vetoes"]
    lines = ["# Leaf veto on validation plants (issue 11)", "",
             f"`{report['command']}` — {report['wall_s']:.0f} s, model {report['model']}, scenes at {report['scale']} "
             f"scale, load average {report['load_average_start'][0]:.1f} at the start, "
             f"{report['load_average_end'][0]:.1f} at the end", "",
             "Success % (physics) per level; each hybrid paired against geometric (wins:losses, exact McNemar p) "
             "and against the veto off.", "",
             "| method | " + " | ".join(f"{lvl} (n={s[lvl]['n']})" for lvl in s) + " |",
             "|---|" + "---|" * len(s)]
    for m in ["geometric", "neural", *(_key(v) for v in vetoes)]:
        cells = []
        for lvl in s:
            e = s[lvl]["methods"][m]
            g, o = e["vs_geometric"], e["vs_veto_off"]
            cell = f"{e['success']:.1f}"
            if m != "geometric":
                cell += f" · vs geo {g['wins']}:{g['losses']} p={g['p']:.2g}"
            if m.startswith("hybrid-veto"):
                cell += f" · vs off {o['wins']}:{o['losses']} p={o['p']:.2g} · vetoed {e['vetoed']}"
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "Where two methods choose differently (plans on another leaf / on the same leaf at another point; "
              "wins:losses of the first where they differ):", "",
              "| pair | " + " | ".join(s) + " |", "|---|" + "---|" * len(s)]
    for pair in s["all"]["differences"]:
        cells = []
        for lvl in s:
            d = s[lvl]["differences"][pair]
            cells.append(f"leaf {d['leaf']['plans']} ({d['leaf']['wins']}:{d['leaf']['losses']}), "
                         f"point {d['point']['plans']} ({d['point']['wins']}:{d['point']['losses']})")
        lines.append(f"| {pair} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> dict[str, Any]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    started, load_start = time.perf_counter(), list(os.getloadavg())
    jobs = [(LEVEL_SEEDS[lvl] + k, lvl) for k in range(args.n) for lvl in args.levels]
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"), initializer=_init,
                             initargs=(args.threads,)) as pool:
        futures = [pool.submit(_job, seed, lvl, args.cache, args.vetoes) for seed, lvl in jobs]
        for k, f in enumerate(futures):
            rows.append(f.result())
            if (k + 1) % 20 == 0:
                print(f"[{time.perf_counter() - started:5.0f} s] {k + 1}/{len(jobs)} plants", file=sys.stderr, flush=True)
    from services.grasp.cnn import GraspCNN

    return {"command": "python -m bench.leaf_veto_validation " + " ".join(sys.argv[1:]),
            "model": GraspCNN(DEFAULT_MODEL).version, "scale": SCALE, "vetoes": list(args.vetoes),
            "seeds": {lvl: [LEVEL_SEEDS[lvl], LEVEL_SEEDS[lvl] + args.n - 1] for lvl in args.levels},
            "summary": summarise(rows, args.vetoes), "plants": rows, "wall_s": time.perf_counter() - started,
            "load_average_start": load_start, "load_average_end": list(os.getloadavg())}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.leaf_veto_validation", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60, help="plants per level")
    parser.add_argument("--levels", type=lambda s: s.split(","), default=list(LEVELS))
    parser.add_argument("--vetoes", type=lambda s: [float(x) for x in s.split(",")], default=list(DEFAULT_VETOES))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", type=Path, default=None, help="folder keeping rendered+perceived plants")
    parser.add_argument("--out", type=Path, default=Path("bench/results/leaf_veto.json"))
    parser.add_argument("--resummarise", action="store_true", help="only recount --out's plants and redraw its .md")
    args = parser.parse_args(argv)
    if args.resummarise:
        report = json.loads(args.out.read_text(encoding="utf-8"))
        report["summary"] = summarise(report["plants"], report["vetoes"])
        args.out.write_text(json.dumps(report, indent=1), encoding="utf-8")
        args.out.with_suffix(".md").write_text(render_markdown(report), encoding="utf-8")
        return 0
    if not 1 <= args.n <= MAX_PLANTS or args.workers < 1 or set(args.levels) - set(LEVELS) or \
            any(not 0 <= v <= 1 for v in args.vetoes) or 0.0 not in args.vetoes:
        print(f"leaf_veto_validation: --n 1..{MAX_PLANTS}, --workers ≥ 1, levels among {','.join(LEVELS)}, "
              "vetoes in [0, 1] including 0 (the veto off, the baseline)", file=sys.stderr)
        return 2
    report = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1), encoding="utf-8")
    md = render_markdown(report)
    args.out.with_suffix(".md").write_text(md, encoding="utf-8")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
