"""Where the grasp stage (`GraspPlanner.plan`) spends its time, and whether a change kept its decisions.

Perceive once, then plan the same scenes with one or more checkouts of the planner:

    python -m bench.grasp_stage_profile perceive --per-level 8 --repeat 3 --out /tmp/scenes.pkl
    python -m bench.grasp_stage_profile ab --scenes /tmp/scenes.pkl --roots /work/wt/base . --out-dir /tmp/ab
    python -m bench.grasp_stage_profile plan --scenes /tmp/scenes.pkl --repeat 5 --out /tmp/new.json

`perceive` renders and perceives scenes of each benchmark set (seeds from `bench/seeds.py`'s
benchmark ranges: for timing only, nothing is tuned on them) and pickles the LeafScenes with their
perception times (median of `--repeat`). `ab` starts one worker process per checkout (its root on
PYTHONPATH) and has them plan every scene in hybrid and geometric mode with the shipped model in
turn, A B then B A, `--repeat` rounds, so a shared machine's load falls on all alike; it writes
one result file per checkout and compares them. `plan` does the same for the current checkout
alone. A result holds per scene and mode the median wall and CPU time of the grasp stage, a
per-stage breakdown (the planner module's own calls wrapped with perf_counter: vertical, graspable
area, score maps, candidates, patches, CNN, corridor checks) and the plan's decision: status,
leaf, pixel, every candidate's scores and verdict, and digests of the patches and the chosen
leaf's maps. `compare` exits 1 unless every run decided as the first did (scores within `--atol`,
digests equal) and prints the medians and their share of PT (perception + grasp) per set and mode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "perceive_scenes", "plan_scenes", "ab_runs", "compare_runs"]

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "services" / "grasp" / "default_model"
SETS = ("mixed", "crowded", "compound", "tilted-without-pose")
MODES = ("hybrid", "geometric")
# Names the planner module imports and calls: each is one stage of the breakdown.
STAGES = ("estimate_vertical", "graspable_area_mm2", "score_leaves", "compute_score_maps", "top_candidates",
          "extract_patches", "decide", "validate_point")


def perceive_scenes(per_level: int, out: Path, *, offset: int = 0, repeat: int = 1) -> None:
    """Render and perceive `per_level` scenes of every set (from its first seed + `offset`) into `out`;
    the perception time kept is the median of `repeat` runs."""
    import cv2

    from bench.seeds import BENCH_SETS
    from services.perception.pipeline import Perception, PerceptionConfig
    from services.sim.scenes import generate_scene

    cv2.setNumThreads(2)
    perception = Perception(PerceptionConfig())
    records = []
    for name in SETS:
        spec = BENCH_SETS[name]
        for seed in range(spec.seeds.start + offset, spec.seeds.start + offset + per_level):
            scene = generate_scene(seed, spec.difficulty)
            times = []
            for _ in range(repeat):
                leaf_scene = perception.perceive(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration,
                                                 scene_id=scene.name,
                                                 camera_pose=scene.camera_pose if spec.camera_pose_reported else None)
                times.append(leaf_scene.info.timing_ms.get("total", 0.0))
            leaf_scene.left_bgr = None  # planning never reads it
            leaf_scene.extras = {}
            records.append({"set": name, "seed": seed, "scene": leaf_scene, "perception_ms": statistics.median(times)})
            print(f"{name} {seed}: {len(leaf_scene.leaves)} leaves, perception "
                  f"{records[-1]['perception_ms']:.0f} ms", file=sys.stderr)
    with out.open("wb") as f:
        pickle.dump(records, f, protocol=pickle.HIGHEST_PROTOCOL)


class _StageClock:
    """Wraps the planner module's stage functions (and the CNN's predict) with perf_counter sums."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = defaultdict(float)
        self._undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, name: str, key: str | None = None) -> None:
        original = getattr(owner, name, None)
        if original is None:
            return
        key = key or name

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.ms[key] += (time.perf_counter() - t0) * 1000

        setattr(owner, name, timed)
        self._undo.append(lambda: setattr(owner, name, original))

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def _digest(*arrays: Any) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(a.tobytes() if a is not None else b"-")
    return h.hexdigest()[:16]


def _decision(result: Any) -> dict[str, Any]:
    plan = result.plan
    maps = result.maps
    return {
        # Bytes of what the sample log keeps: the patches, and the chosen leaf's maps.
        "patches_sha1": _digest(result.patches, result.pixels),
        "maps_sha1": None if maps is None else _digest(maps.mask, maps.edge_mm, *(maps.maps[k] for k in sorted(maps.maps))),
        "status": plan.status, "leaf": plan.leaf_id, "reason": plan.reason, "decided_by": plan.decided_by,
        "vertical": plan.vertical,
        "pixel": list(plan.grasp.pixel) if plan.grasp else None,
        "point_m": list(plan.grasp.point_m) if plan.grasp else None,
        "approach": list(plan.grasp.approach) if plan.grasp else None,
        "score": plan.grasp.score if plan.grasp else None,
        "leaves": [[s.id, s.score] for s in plan.leaves],
        "candidates": [[list(c.pixel), c.geometric, c.cnn, c.confidence, c.weight, c.score, c.validated, c.rejected]
                       for c in plan.candidates],
    }


class _Session:
    """One checkout's planner on the pickled scenes: plans one (scene, mode) at a time."""

    def __init__(self, scenes_path: Path, *, model_dir: Path, threads: int, stages: bool) -> None:
        import cv2

        import services.grasp.planner as planner_module
        import services.grasp.validation as validation_module
        from services.grasp.cnn import GraspCNN
        from services.grasp.config import GraspConfig
        from services.grasp.planner import GraspPlanner

        cv2.setNumThreads(2)
        with scenes_path.open("rb") as f:
            self.records: list[dict[str, Any]] = pickle.load(f)
        self.planner_file = planner_module.__file__
        cnn = GraspCNN(model_dir, num_threads=threads)
        self.planners = {mode: GraspPlanner(GraspConfig(mode=mode), cnn) for mode in MODES}
        self.clock = _StageClock()
        if stages:
            for name in STAGES:
                self.clock.wrap(planner_module, name)
            self.clock.wrap(cnn, "predict", "cnn.predict")
            self.clock.wrap(validation_module, "check_corridor")
        for _ in range(2):  # warm up: onnxruntime's first runs, numpy/cv2 caches
            self.planners["hybrid"].plan(self.records[0]["scene"])

    def plan_one(self, index: int, mode: str) -> dict[str, Any]:
        self.clock.ms.clear()
        c0, t0 = time.process_time(), time.perf_counter()
        result = self.planners[mode].plan(self.records[index]["scene"])
        ms, cpu_ms = (time.perf_counter() - t0) * 1000, (time.process_time() - c0) * 1000
        return {"grasp_ms": ms, "cpu_ms": cpu_ms, "stages_ms": dict(self.clock.ms), "decision": _decision(result)}


def _row(rec: dict[str, Any], mode: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    keys = sorted({k for run in runs for k in run["stages_ms"]})
    return {"set": rec["set"], "seed": rec["seed"], "mode": mode,
            "grasp_ms": statistics.median(run["grasp_ms"] for run in runs),
            "grasp_ms_all": [run["grasp_ms"] for run in runs],
            "cpu_ms": statistics.median(run["cpu_ms"] for run in runs), "perception_ms": rec["perception_ms"],
            "stages_ms": {k: statistics.median(run["stages_ms"].get(k, 0.0) for run in runs) for k in keys},
            "decision": runs[-1]["decision"]}


def _write(out: Path, rows: list[dict[str, Any]], planner_file: str, repeat: int, threads: int) -> None:
    meta = {"planner": planner_file, "load_average": os.getloadavg(), "repeat": repeat, "threads": threads,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


def plan_scenes(scenes_path: Path, out: Path, *, repeat: int, model_dir: Path, threads: int,
                stages: bool) -> None:
    """Plan every pickled scene in each mode `repeat` times; write timings and decisions to `out`."""
    session = _Session(scenes_path, model_dir=model_dir, threads=threads, stages=stages)
    rows = [_row(rec, mode, [session.plan_one(i, mode) for _ in range(repeat)])
            for i, rec in enumerate(session.records) for mode in MODES]
    session.clock.restore()
    _write(out, rows, session.planner_file, repeat, threads)
    print(f"planned {len(session.records)} scenes x {len(MODES)} modes x {repeat} with {session.planner_file} "
          f"(load average {os.getloadavg()[0]:.1f})", file=sys.stderr)


def _serve(scenes_path: Path, *, model_dir: Path, threads: int, stages: bool) -> None:
    """Worker of `ab`: plans the "index mode" lines read from stdin, one JSON line out for each."""
    session = _Session(scenes_path, model_dir=model_dir, threads=threads, stages=stages)
    print(json.dumps({"planner": session.planner_file, "scenes": len(session.records)}), flush=True)
    for line in sys.stdin:
        index, mode = line.split()
        print(json.dumps(session.plan_one(int(index), mode)), flush=True)


def ab_runs(scenes_path: Path, roots: Sequence[Path], out_dir: Path, *, repeat: int, model_dir: Path,
            threads: int, stages: bool) -> list[Path]:
    """Time the checkouts at `roots` interleaved: one worker process each, every (scene, mode)
    planned by each in turn, the order reversed every other round (A B B A …), so load drift on a
    shared machine falls on all of them alike. One result file per checkout in `out_dir`."""
    import subprocess

    workers = []
    for root in roots:
        env = {**os.environ, "PYTHONPATH": str(root)}
        cmd = [sys.executable, str(Path(__file__).resolve()), "serve", "--scenes", str(scenes_path),
               "--model", str(model_dir), "--threads", str(threads), *([] if stages else ["--no-stages"])]
        proc = subprocess.Popen(cmd, cwd=root, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        hello = json.loads(proc.stdout.readline())
        workers.append((proc, hello))
    with scenes_path.open("rb") as f:
        records = [{k: v for k, v in rec.items() if k != "scene"} for rec in pickle.load(f)]
    runs: list[dict[tuple[int, str], list[dict[str, Any]]]] = [defaultdict(list) for _ in workers]
    for r in range(repeat):
        for i in range(len(records)):
            for mode in MODES:
                order = range(len(workers)) if (r + i) % 2 == 0 else reversed(range(len(workers)))
                for w in order:
                    proc = workers[w][0]
                    assert proc.stdin is not None and proc.stdout is not None
                    proc.stdin.write(f"{i} {mode}\n")
                    proc.stdin.flush()
                    runs[w][(i, mode)].append(json.loads(proc.stdout.readline()))
    outs = []
    for w, (proc, hello) in enumerate(workers):
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait()
        rows = [_row(rec, mode, runs[w][(i, mode)]) for i, rec in enumerate(records) for mode in MODES]
        out = out_dir / f"{Path(roots[w]).name}.json"
        _write(out, rows, hello["planner"], repeat, threads)
        outs.append(out)
    return outs


def _same(a: Any, b: Any, atol: float) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= atol
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y, atol) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def compare_runs(paths: Sequence[Path], *, atol: float = 1e-5) -> int:
    """Print per set and mode the median grasp-stage ms and its share of PT for every run; 1 when
    any run's decisions differ from the first run's."""
    runs = [json.loads(p.read_text()) for p in paths]
    bad = compared = 0
    ref = {(r["set"], r["seed"], r["mode"]): r["decision"] for r in runs[0]["rows"]}
    for path, run in zip(paths[1:], runs[1:], strict=True):
        for r in run["rows"]:
            key = (r["set"], r["seed"], r["mode"])
            compared += 1
            if key not in ref or not _same(ref[key], r["decision"], atol):
                bad += 1
                print(f"DIFFERENT {path.name}: {key}\n  {ref.get(key)}\n  {r['decision']}")
    print(f"decisions: {bad} of {compared} plans differ from {paths[0].name} (atol {atol:g})")
    header = "| set | mode | " + " | ".join(f"{p.stem} grasp ms (share of PT) / CPU ms" for p in paths) + " |"
    print(header)
    print("|---|---|" + "---|" * len(paths))
    for name in (*SETS, "all"):
        for mode in MODES:
            cells = []
            for run in runs:
                rows = [r for r in run["rows"] if r["mode"] == mode and (name == "all" or r["set"] == name)]
                if not rows:
                    continue
                g = statistics.median(r["grasp_ms"] for r in rows)
                pt = statistics.median(r["grasp_ms"] + r["perception_ms"] for r in rows)
                cpu = statistics.median(r.get("cpu_ms", float("nan")) for r in rows)
                cells.append(f"{g:.1f} ({100 * g / pt:.0f} % of {pt:.0f}) / {cpu:.1f}")
            if cells:
                print(f"| {name} | {mode} | " + " | ".join(cells) + " |")
    for path, run in zip(paths, runs, strict=True):
        print(f"{path.stem}: {run['meta']['planner']}, load average {run['meta']['load_average']}")
        for name in SETS:
            for mode in MODES:
                rows = [r for r in run["rows"] if r["mode"] == mode and r["set"] == name]
                keys = sorted({k for r in rows for k in r["stages_ms"]})
                if keys:
                    parts = ", ".join(f"{k} {statistics.median(r['stages_ms'].get(k, 0.0) for r in rows):.2f}"
                                      for k in keys)
                    print(f"  {name} {mode} stage medians (ms): {parts}")
    return 1 if bad else 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("perceive", help="render and perceive scenes once, pickle them")
    p.add_argument("--per-level", type=int, default=8)
    p.add_argument("--offset", type=int, default=0, help="seeds from each set's first + this")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--repeat", type=int, default=1, help="perception runs per scene (its time: their median)")
    q = sub.add_parser("plan", help="plan the pickled scenes, timing each stage")
    q.add_argument("--scenes", type=Path, required=True)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--repeat", type=int, default=5)
    q.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    q.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (the service's default 1)")
    q.add_argument("--no-stages", action="store_true", help="time the whole plan only (no wrappers)")
    w = sub.add_parser("serve", help="(ab's worker) plan 'index mode' lines from stdin")
    w.add_argument("--scenes", type=Path, required=True)
    w.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    w.add_argument("--threads", type=int, default=1)
    w.add_argument("--no-stages", action="store_true")
    a = sub.add_parser("ab", help="time checkouts interleaved (one worker each), then compare them")
    a.add_argument("--scenes", type=Path, required=True)
    a.add_argument("--roots", type=Path, nargs="+", required=True, help="checkouts; the first is the reference")
    a.add_argument("--out-dir", type=Path, required=True)
    a.add_argument("--repeat", type=int, default=5)
    a.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    a.add_argument("--threads", type=int, default=1)
    a.add_argument("--no-stages", action="store_true")
    a.add_argument("--atol", type=float, default=0.0)
    c = sub.add_parser("compare", help="same decisions? grasp-stage medians per set and mode")
    c.add_argument("runs", type=Path, nargs="+")
    c.add_argument("--atol", type=float, default=1e-5)
    args = parser.parse_args(argv)
    if args.command == "perceive":
        perceive_scenes(args.per_level, args.out, offset=args.offset, repeat=args.repeat)
        return 0
    if args.command == "plan":
        plan_scenes(args.scenes, args.out, repeat=args.repeat, model_dir=args.model, threads=args.threads,
                    stages=not args.no_stages)
        return 0
    if args.command == "serve":
        _serve(args.scenes, model_dir=args.model, threads=args.threads, stages=not args.no_stages)
        return 0
    if args.command == "ab":
        args.out_dir.mkdir(parents=True, exist_ok=True)
        outs = ab_runs(args.scenes, args.roots, args.out_dir, repeat=args.repeat, model_dir=args.model,
                       threads=args.threads, stages=not args.no_stages)
        return compare_runs(outs, atol=args.atol)
    return compare_runs(args.runs, atol=args.atol)


if __name__ == "__main__":
    sys.exit(main())
