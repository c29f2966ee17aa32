"""The fleet learning benchmark (issue 11): simulated gantries sharing one trainer learn from the
physics' outcomes of their own grasps, round after round, and every served model is judged on
held-out plants against frozen geometric on the same plants.

Per round each gantry samples fresh plants (compound and crowded in turn) with the model it serves:
perception → plan (hybrid, leaf veto, bounded exploration) → the grasp physics' verdict (the code
that decides the simulated gripper's close) → its sample log (SQLite, the grasp service's) → the
trainer pulls and acknowledges (`SampleLog.batch`/`acknowledge`, what the puller asks over Zenoh) →
trains on the outcomes with teacher labels as a small-weight prior → gates the challenger (a frozen
simulated set judged by the same physics + a doubly robust off-policy estimate on held-out logged
plants) → registers and signs a release (the trainer's `encode_release`) → every gantry's model
slot verifies and hot-swaps it (`ModelSlot.offer_payload`). A sequential test on each release's
live outcomes rolls back automatically. In-process: no ptys, HTTP or Zenoh; the library code the
services run. Scenes are rendered at half resolution (the teacher's scale) to fit the time budget.

    python -m bench.learning_bench --out bench/results/learning.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import sys
import tempfile
import time
import uuid
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from bench.judge import bootstrap_ci
from bench.seeds import LEARNING_FLEET_SEEDS, LEARNING_GATE_SEEDS, LEARNING_HELDOUT_SEEDS
from services.grasp.candidates import valid_depth_fractions
from services.grasp.cnn import GraspCNN
from services.grasp.config import GraspConfig
from services.grasp.exploration import ExplorationConfig, Explorer
from services.grasp.model_slot import ModelSlot
from services.grasp.planner import GraspPlanner
from services.grasp.sample_log import LoggedCandidate, SampleLog
from services.trainer.fleet_gate import LEVELS, GateWorld, ScoreCache, decide_release, execute, make_world
from services.trainer.offpolicy import LoggedPlan, SequentialWatch, calibration
from services.trainer.registry import ModelRegistry
from shared.messages import GraspOutcome

__all__ = ["main", "run"]

log = logging.getLogger("bench.learning_bench")

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "services" / "grasp" / "default_model"
SCALE = 0.5  # the teacher's resolution: a scene renders in ~1.2 s instead of ~5 s here
HOLDOUT_SALT = "learning-bench-ope"
OPE_HOLDOUT_SHARE = 0.25  # plants whose logged plans the off-policy estimate uses, never trained on


World = GateWorld  # one plant: its perceived scene and its physics (services/trainer/fleet_gate.py)


def judge(world: World, planner: GraspPlanner) -> tuple[bool, str, Any]:
    """(success, reason, PlanResult) of one plan executed in the world by the grasp physics."""
    return execute(world, planner)


_WORKER: dict[str, Any] = {}


def _worker_init(threads: int) -> None:
    import cv2

    from services.perception.pipeline import Perception

    cv2.setNumThreads(threads)
    _WORKER["perception"] = Perception()


def _worker_make(seed: int, calibration_: Any, cache: Path | None) -> World:
    return make_world(seed, _WORKER["perception"], calibration_, cache)


class WorldSource:
    """The worlds the bench needs, in the order it needs them, made ahead by `workers` processes
    (none: in this process). A world is made once whatever uses it: the learning hybrid and frozen
    geometric judge the same fleet plant, held-out and gate plants serve every round."""

    def __init__(self, order: Sequence[int], calibration_: Any, cache: Path | None, workers: int, threads: int,
                 ahead: int = 12) -> None:
        self._order = list(order)
        self._calib, self._cache = calibration_, cache
        self._ahead = ahead
        self._next = 0
        self.waited_s = 0.0  # the loop's time waiting for a world (all of it with no workers)
        self._futures: dict[int, Any] = {}
        self._pool = None
        self._perception: Any = None
        if workers > 0:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                             initargs=(threads,))
            self._fill()
        else:
            from services.perception.pipeline import Perception

            self._perception = Perception()

    def _fill(self) -> None:
        assert self._pool is not None
        while self._next < len(self._order) and len(self._futures) < self._ahead:
            seed = self._order[self._next]
            self._futures[seed] = self._pool.submit(_worker_make, seed, self._calib, self._cache)
            self._next += 1

    def get(self, seed: int) -> World:
        t0 = time.perf_counter()
        try:
            if self._pool is None:
                return make_world(seed, self._perception, self._calib, self._cache)
            if seed not in self._futures:
                raise KeyError(f"world {seed} was not asked for ahead (order: {self._order[:3]}…)")
            world: World = self._futures.pop(seed).result()
            self._fill()
            return world
        finally:
            self.waited_s += time.perf_counter() - t0

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)


def learning_config(veto: float, exploration: ExplorationConfig | None = None) -> GraspConfig:
    return GraspConfig(mode="hybrid", cnn_leaf_veto=veto, exploration=exploration or ExplorationConfig())


class Gantry:
    """One simulated gantry: its sample log, its model slot (verifies signed releases), its explorer."""

    def __init__(self, gantry_id: str, workdir: Path, public_key: Path, config: GraspConfig) -> None:
        self.gantry_id = gantry_id
        self.config = config
        self.log = SampleLog(workdir / f"{gantry_id}_samples.sqlite", gantry_id)
        self.slot = ModelSlot(public_key_path=public_key, workdir=workdir / f"{gantry_id}_models")
        self.explorer = Explorer(config.exploration)
        self.cursor = 0

    def cycle(self, world: World) -> dict[str, Any]:
        cnn = self.slot.cnn
        planner = GraspPlanner(self.config, cnn, self.explorer)
        success, reason, result = judge(world, planner)
        plan = result.plan
        fractions = (valid_depth_fractions(world.scene, result.pixels, self.config.patch_footprint_m)
                     if len(result.pixels) else np.zeros(0, np.float32))
        cands = []
        if result.patches.shape[0] == len(plan.candidates) == len(fractions):
            cands = [LoggedCandidate(i, c.geometric, c.cnn, float(fractions[i]), c.validated,
                                     result.action_probs.get(i, 0.0)) for i, c in enumerate(plan.candidates)]
        patches = result.patches if cands else np.zeros((0, 9, 32, 32), np.float32)
        self.log.record_plan(plan, patches, cands, result.chosen_index if cands else None)
        kind = "no_target" if reason == "no_target" else ("held" if success else "empty")
        self.log.record_outcome(GraspOutcome(outcome_id=uuid.uuid4().hex[:12], plan_id=plan.plan_id,
                                             cycle_id=plan.cycle_id or plan.plan_id, gantry_id=self.gantry_id,
                                             plant_id=world.name, outcome=kind, reason=reason,
                                             at=datetime.now(UTC)))
        return {"plant": world.name, "level": world.level, "success": success, "reason": reason,
                "choice": result.choice, "propensity": result.propensity, "model": cnn.version if cnn else None,
                "vetoed": "CNN predicts failure" in (plan.reason or "")}


def _holdout(plant: str) -> bool:
    digest = hashlib.sha256(f"{HOLDOUT_SALT}\x00{plant}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < OPE_HOLDOUT_SHARE


@dataclass
class Trainer:
    """The site trainer, in-process: pulls every gantry's samples, trains, gates, signs, releases."""

    workdir: Path
    registry: ModelRegistry
    signer: Any
    veto: float
    plans: dict[str, LoggedPlan] = field(default_factory=dict)
    teacher: list[Any] = field(default_factory=list)  # PatchDataset per plant (prior labels)
    decisions: list[dict[str, Any]] = field(default_factory=list)
    gate_cache: dict[str, list[bool]] = field(default_factory=dict)  # frozen-set successes by model version
    release_sequence: int = 0  # each release, a rollback included, goes out with a higher one
    score_cache: ScoreCache = field(default_factory=ScoreCache)

    def pull(self, gantries: Sequence[Gantry]) -> int:
        """Page each gantry's sample feed after its cursor (labelled and unlabelled neighbours: the
        off-policy estimate needs the whole candidate set), group by plan, acknowledge."""
        got = 0
        for g in gantries:
            more = True
            rows: list[Any] = []
            patch_rows: list[np.ndarray] = []
            while more:
                records, patches, g.cursor, more = g.log.batch(after=g.cursor, limit=500, labelled_only=False)
                rows.extend(records)
                patch_rows.extend(patches)
            g.log.acknowledge(g.cursor)
            by_plan: dict[str, list[int]] = {}
            for k, r in enumerate(rows):
                by_plan.setdefault(r.plan_id, []).append(k)
            for plan_id, idx in by_plan.items():
                recs = sorted((rows[k] for k in idx), key=lambda r: r.candidate_index)
                order = sorted(idx, key=lambda k: rows[k].candidate_index)
                chosen = [r for r in recs if r.chosen]
                if not chosen or chosen[0].label is None:
                    continue
                c = chosen[0]
                self.plans[f"{g.gantry_id}/{plan_id}"] = LoggedPlan(
                    plan_id=f"{g.gantry_id}/{plan_id}", plant=c.plant_id or c.scene_id,
                    patches=np.stack([patch_rows[k] for k in order]).astype(np.float32),
                    geometric=np.array([r.geometric for r in recs], np.float32),
                    valid=np.array([bool(r.validated) for r in recs]),
                    executed=c.candidate_index, propensity=float(c.propensity or 1.0), reward=int(c.label),
                    reason=c.reason)
                got += 1
        return got

    def add_teacher(self, world: World, seed: int) -> None:
        from services.trainer.dataset import PatchDataset
        from services.trainer.teacher import teacher_samples

        if _holdout(world.name):
            return
        planner = GraspPlanner(GraspConfig(mode="geometric"))
        patches, labels, kinds = teacher_samples(world.scene, planner, np.random.default_rng(seed))
        if len(labels):
            self.teacher.append(PatchDataset(patches, labels, np.full(len(labels), world.name),
                                             np.full(len(labels), "teacher"),
                                             np.array([f"teacher/{world.name}/{k}" for k in range(len(labels))])))

    def dataset(self) -> Any:
        from services.trainer.dataset import PatchDataset

        train = [p for p in self.plans.values() if not _holdout(p.plant)]
        outcome = PatchDataset(np.stack([p.patches[p.executed] for p in train]),
                               np.array([p.reward for p in train], np.uint8), np.array([p.plant for p in train]),
                               np.full(len(train), "outcome"), np.array([p.plan_id for p in train]))
        return PatchDataset.concat([outcome, *self.teacher])

    def holdout_plans(self) -> list[LoggedPlan]:
        return [p for p in self.plans.values() if _holdout(p.plant)]

    def train(self, round_no: int, args: argparse.Namespace) -> tuple[Path, Any, dict[str, Any]]:
        import torch

        from services.trainer.export import export_result
        from services.trainer.train import TrainConfig, train_graspcnn

        torch.set_num_threads(args.threads)
        ds = self.dataset()
        config = TrainConfig(teacher_weight=args.teacher_weight, pos_weight_mode="balanced",
                             max_epochs=args.epochs, patience=8, max_wall_time_s=args.train_budget_s,
                             augment_copies=1, num_threads=args.threads, seed=round_no)
        t0 = time.perf_counter()
        result = train_graspcnn(ds, config)
        staging = Path(tempfile.mkdtemp(dir=self.registry.model_root, prefix=".staging-"))
        try:
            champion = self.registry.resolve("champion")
            parent = self.registry.manifest(champion).version
        except Exception:
            parent = None
        manifest = export_result(result, staging, version=f"graspcnn-fleet-r{round_no}-{uuid.uuid4().hex[:6]}",
                                 parent=parent, overwrite=True)
        info = {"samples": len(ds), "outcome_samples": int((ds.sources == "outcome").sum()),
                "outcome_positives": int(ds.labels[ds.sources == "outcome"].sum()),
                "teacher_samples": int((ds.sources == "teacher").sum()), "epochs": result.report.epochs_run,
                "val_loss": result.report.val_loss, "train_s": time.perf_counter() - t0, "version": manifest.version}
        return staging, manifest, info

    def scores(self, cnn: GraspCNN | None, plan: LoggedPlan) -> np.ndarray | None:
        return self.score_cache.of(cnn, plan)

    def release(self, version: int, gantries: Sequence[Gantry]) -> list[str]:
        from services.trainer.service import encode_release

        manifest_json = self.registry.manifest_json(version)
        self.release_sequence += 1
        _, payload = encode_release(manifest_json, self.registry.model_bytes(version), self.signer,
                                    sequence=self.release_sequence)
        return [g.slot.offer_payload(payload).version for g in gantries]


def _pct(xs: Sequence[bool]) -> float | None:
    return 100.0 * float(np.mean(xs)) if len(xs) else None


def _ci(xs: Sequence[bool]) -> list[float] | None:
    ci = bootstrap_ci(list(xs))
    return None if ci is None else [round(ci[0], 1), round(ci[1], 1)]


def _mcnemar(a: Sequence[bool], b: Sequence[bool]) -> dict[str, Any]:
    wins = sum(x and not y for x, y in zip(a, b, strict=True))
    losses = sum(y and not x for x, y in zip(a, b, strict=True))
    n, k = wins + losses, min(wins, losses)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
    return {"wins": wins, "losses": losses, "p": p}


def _evaluate(worlds: Sequence[World], cnn: GraspCNN | None, cfg: GraspConfig) -> list[tuple[bool, str]]:
    planner = GraspPlanner(cfg, cnn)
    out = []
    for w in worlds:
        ok, reason, _ = judge(w, planner)
        out.append((ok, reason))
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    import cv2

    from services.sim.scenes import DEFAULT_CALIBRATION
    from shared.signing import ReleaseSigner, generate_keypair

    cv2.setNumThreads(args.threads)
    started = time.perf_counter()
    load_start = list(os.getloadavg())  # the machine is shared: its load says what the wall times mean
    calib = DEFAULT_CALIBRATION.scaled(SCALE)
    work = Path(tempfile.mkdtemp(prefix="learning_bench_"))
    private, public = generate_keypair(work / "keys")
    signer = ReleaseSigner.from_file(private)
    registry = ModelRegistry(work / "registry")
    registry.seed(DEFAULT_MODEL)
    trainer = Trainer(work, registry, signer, args.veto)
    explore = ExplorationConfig(policy="epsilon" if args.epsilon > 0 else "off", epsilon=args.epsilon, top_k=3,
                                budget_share=args.budget, budget_window=100)
    gantries = [Gantry(f"g{k + 1}", work, public,
                       learning_config(args.veto, explore.model_copy(update={"seed": 1000 + k})))
                for k in range(args.gantries)]
    greedy_cfg = learning_config(args.veto)  # what held-out evaluation runs: no exploration
    geometric = GraspPlanner(GraspConfig(mode="geometric"))
    served = trainer.release(registry.resolve("champion"), gantries)
    registry.record_decision("release", registry.resolve("champion"), reason="initial champion (shipped default)",
                             served=served)

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - started:6.0f} s] {msg}", file=sys.stderr, flush=True)

    heldout_seeds = list(range(LEARNING_HELDOUT_SEEDS.start, LEARNING_HELDOUT_SEEDS.start + args.heldout))
    gate_seeds = list(range(LEARNING_GATE_SEEDS.start, LEARNING_GATE_SEEDS.start + args.gate))
    fleet_seeds = list(range(LEARNING_FLEET_SEEDS.start, LEARNING_FLEET_SEEDS.start + args.rounds * args.plants))
    # Every world once, in the order used, made ahead by worker processes: while a round trains,
    # the next round's plants are rendered (a round's worth ahead).
    worlds = WorldSource([*heldout_seeds, *gate_seeds, *fleet_seeds], calib, args.cache, args.workers, args.threads,
                         ahead=max(12, args.plants))
    heldout = [worlds.get(s) for s in heldout_seeds]
    progress(f"{len(heldout)} held-out plants perceived")
    gate_worlds = [worlds.get(s) for s in gate_seeds]
    progress(f"{len(gate_worlds)} gate plants perceived")
    geo_heldout = _evaluate(heldout, None, GraspConfig(mode="geometric"))

    eval_s = [0.0]

    def heldout_eval(cnn: GraspCNN | None) -> dict[str, Any]:
        t0 = time.perf_counter()
        res = _evaluate(heldout, cnn, greedy_cfg)
        eval_s[0] += time.perf_counter() - t0
        out: dict[str, Any] = {"model": cnn.version if cnn else None}
        for name, pick in (("all", None), *((lvl, lvl) for lvl in LEVELS)):
            idx = [i for i, w in enumerate(heldout) if pick is None or w.level == pick]
            a, b = [res[i][0] for i in idx], [geo_heldout[i][0] for i in idx]
            out[name] = {"n": len(idx), "hybrid": _pct(a), "hybrid_ci": _ci(a), "geometric": _pct(b),
                         "geometric_ci": _ci(b), "paired": _mcnemar(a, b),
                         "hybrid_failures": dict(Counter(res[i][1] for i in idx if not res[i][0])),
                         "geometric_failures": dict(Counter(geo_heldout[i][1] for i in idx if not geo_heldout[i][0]))}
        out["_successes"] = [r[0] for r in res]
        return out

    rounds: list[dict[str, Any]] = []
    champion_cnn = gantries[0].slot.cnn
    evals = [heldout_eval(champion_cnn)]
    progress(f"round 0 held-out: hybrid {evals[0]['all']['hybrid']:.1f} % geometric {evals[0]['all']['geometric']:.1f} %")
    fleet_seed = LEARNING_FLEET_SEEDS.start
    watch: SequentialWatch | None = None
    last_live_rate: float | None = None
    for r in range(1, args.rounds + 1):
        t_round = time.perf_counter()
        live: list[dict[str, Any]] = []
        geo_live: list[bool] = []
        rolled_back = None
        for k in range(args.plants):
            world = worlds.get(fleet_seed)
            g = gantries[k % len(gantries)]
            rec = g.cycle(world)
            live.append(rec)
            geo_live.append(judge(world, geometric)[0])
            trainer.add_teacher(world, fleet_seed)
            fleet_seed += 1
            if watch is not None and rolled_back is None:
                verdict = watch.add(rec["success"])
                if verdict == "rollback":
                    bad = registry.resolve("champion")
                    previous = registry.rollback()
                    served = trainer.release(previous, gantries)
                    entry = registry.record_decision(
                        "rollback", previous, replaced=bad, live_success=watch.success_rate, baseline=watch.baseline,
                        llr=watch.llr, outcomes=watch.seen, served=served)
                    trainer.decisions.append(entry)
                    rolled_back = entry
                    watch = None
                elif verdict == "keep":
                    entry = registry.record_decision("keep", registry.resolve("champion"),
                                                     live_success=watch.success_rate, baseline=watch.baseline,
                                                     llr=watch.llr, outcomes=watch.seen)
                    trainer.decisions.append(entry)
                    watch = None
        t_fleet = time.perf_counter() - t_round
        pulled = trainer.pull(gantries)
        live_ok = [x["success"] for x in live]
        explored = [x for x in live if x["choice"] == "explore"]
        greedy_live = [x for x in live if x["choice"] != "explore"]
        progress(f"round {r}: fleet {_pct(live_ok):.1f} % vs geometric {_pct(geo_live):.1f} % on the same plants; "
                 f"{len(explored)} explored; pulled {pulled} plans")
        # Train → gate → release.
        n_train = sum(not _holdout(p.plant) for p in trainer.plans.values())
        if n_train < 16:
            progress(f"round {r}: {n_train} training plans, fewer than a batch: no training")
            rounds.append({"round": r, "plants": len(live), "fleet_success": _pct(live_ok), "skipped": True})
            continue
        staging, manifest, info = trainer.train(r, args)
        challenger = GraspCNN(staging)
        challenger.canary()
        champion_version = registry.resolve("champion")
        champion = GraspCNN(registry.model_dir(champion_version))
        hold = trainer.holdout_plans()
        # The DR reward model: the fleet's training-side success rate for every action (see
        # fleet_gate.decide_release) — the same gate the trainer service's jobs release by.
        base_rate = float(np.mean([p.reward for p in trainer.plans.values() if not _holdout(p.plant)]))
        decision = decide_release(challenger, champion, gate_worlds, hold, greedy_cfg, reward_baseline=base_rate,
                                  seed=r, frozen_cache=trainer.gate_cache, scores=trainer.score_cache)
        passed, reasons = decision.passed, decision.reasons
        ope = decision.ope
        numbers = {"frozen_challenger": decision.frozen_challenger, "frozen_champion": decision.frozen_champion,
                   "frozen_n": decision.frozen_n, "ope": ope.model_dump() if ope else {}, "holdout_plans": len(hold),
                   "calibration_brier": decision.calibration_brier, "calibration_ece": decision.calibration_ece,
                   "train": info, "reasons": reasons}
        if passed:
            version = registry.commit(staging)
            registry.promote(version)
            served = trainer.release(version, gantries)
            entry = registry.record_decision("release", version, champion_before=champion_version, served=served,
                                             **numbers)
            last_live_rate = _pct(live_ok)
            watch = SequentialWatch((last_live_rate or 0.0) / 100.0, worse_by=args.watch_worse_by,
                                    window=args.watch_window, min_outcomes=min(20, args.plants // 2))
        else:
            import shutil
            shutil.rmtree(staging, ignore_errors=True)
            entry = registry.record_decision("reject", None, candidate=manifest.version, champion=champion_version,
                                             **numbers)
        trainer.decisions.append(entry)
        served_cnn = gantries[0].slot.cnn
        ev = heldout_eval(served_cnn)
        # Would a later evaluation show the shipped model worse than the one it replaced?
        prev = evals[-1]
        ev["vs_previous"] = _mcnemar(ev["_successes"], prev["_successes"])
        evals.append(ev)
        rounds.append({
            "round": r, "plants": len(live), "fleet_success": _pct(live_ok), "fleet_success_ci": _ci(live_ok),
            "fleet_geometric": _pct(geo_live), "fleet_geometric_ci": _ci(geo_live),
            "paired_fleet": _mcnemar(live_ok, geo_live),
            "explored": len(explored), "explored_success": _pct([x["success"] for x in explored]),
            "greedy_success": _pct([x["success"] for x in greedy_live]),
            "vetoed": sum(x["vetoed"] for x in live),
            "failures": dict(Counter(x["reason"] for x in live if not x["success"])),
            "models_served": dict(Counter(str(x["model"]) for x in live)),
            "gate": {"passed": passed, **numbers}, "rollback": rolled_back,
            "served_after": served_cnn.version if served_cnn else None,
            "heldout": {k: v for k, v in ev.items() if k != "_successes"},
            "fleet_s": t_fleet, "round_s": time.perf_counter() - t_round})
        progress(f"round {r}: gate {'passed' if passed else 'rejected'} ({'; '.join(reasons)}); serving "
                 f"{rounds[-1]['served_after']}; held-out hybrid {ev['all']['hybrid']:.1f} % vs geometric "
                 f"{ev['all']['geometric']:.1f} % (compound {ev['compound']['hybrid']:.1f}/{ev['compound']['geometric']:.1f},"
                 f" crowded {ev['crowded']['hybrid']:.1f}/{ev['crowded']['geometric']:.1f})")
    worlds.close()  # the workers' CPU time is counted once they have exited
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    final_cnn = gantries[0].slot.cnn
    final_hold = trainer.holdout_plans()
    final_cal = calibration([float(trainer.scores(final_cnn, p)[p.executed]) for p in final_hold],
                            [p.reward for p in final_hold]) if final_cnn else None
    report = {
        "command": "python -m bench.learning_bench " + " ".join(sys.argv[1:]),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "scale": SCALE, "levels": LEVELS, "gantries": len(gantries),
        "seeds": {"fleet": [LEARNING_FLEET_SEEDS.start, fleet_seed - 1], "heldout": [heldout_seeds[0], heldout_seeds[-1]],
                  "gate": [gate_seeds[0], gate_seeds[-1]]},
        "round0_heldout": {k: v for k, v in evals[0].items() if k != "_successes"},
        "rounds": rounds,
        "decisions": registry.decisions(),
        "final_calibration": final_cal.model_dump() if final_cal else None,
        "wall_s": time.perf_counter() - started,
        "world_wait_s": worlds.waited_s,
        "cpu_s": own.ru_utime + own.ru_stime, "workers_cpu_s": kids.ru_utime + kids.ru_stime,
        "load_average_start": load_start, "load_average_end": list(os.getloadavg()),
        "heldout_eval_s": eval_s[0],
    }
    for g in gantries:
        g.log.close()
    return report


def _png(report: dict[str, Any], path: Path) -> None:
    """The learning curve: held-out success per round (learning hybrid, frozen geometric, with 95 %
    intervals) and the fleet's live success, drawn with OpenCV (no plotting library here)."""
    import cv2

    w, h, left, right, top, bottom = 900, 560, 80, 220, 50, 70
    img = np.full((h, w, 3), 255, np.uint8)
    done = [r for r in report["rounds"] if "heldout" in r]
    evs = [report["round0_heldout"], *[r["heldout"] for r in done]]
    xs = list(range(len(evs)))
    vals = [e["all"]["hybrid"] for e in evs] + [e["all"]["geometric"] for e in evs] + \
        [r["fleet_success"] for r in done]
    lo = max(0.0, math.floor(min(vals) / 10) * 10 - 10)
    hi = 100.0

    def px(x: float, y: float) -> tuple[int, int]:
        return (int(left + (w - left - right) * x / max(len(evs) - 1, 1)),
                int(top + (h - top - bottom) * (hi - y) / (hi - lo)))

    for y in np.arange(lo, hi + 0.1, 10):
        cv2.line(img, px(0, y), px(len(evs) - 1, y), (225, 225, 225), 1)
        cv2.putText(img, f"{y:.0f}", (left - 40, px(0, y)[1] + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for x in xs:
        cv2.putText(img, str(x), (px(x, lo)[0] - 5, h - bottom + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    series = [("learning hybrid (held-out)", [e["all"]["hybrid"] for e in evs], [e["all"]["hybrid_ci"] for e in evs],
               (200, 80, 0), xs),
              ("frozen geometric (held-out)", [e["all"]["geometric"] for e in evs],
               [e["all"]["geometric_ci"] for e in evs], (0, 0, 200), xs),
              ("fleet live, learning", [r["fleet_success"] for r in done],
               [r["fleet_success_ci"] for r in done], (0, 150, 0), xs[1:])]
    for k, (name, ys, cis, colour, sx) in enumerate(series):
        pts = [px(x + 0.04 * (k - 1), y) for x, y in zip(sx, ys, strict=True)]
        for x, ci in zip(sx, cis, strict=True):
            if ci:
                cv2.line(img, px(x + 0.04 * (k - 1), ci[0]), px(x + 0.04 * (k - 1), ci[1]), colour, 1)
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, colour, -1)
        cv2.putText(img, name, (w - right + 10, top + 20 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1)
    cv2.putText(img, "success % (physics judge), 95 % bootstrap intervals", (left, top - 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.putText(img, "round (0 = shipped default model)", (left + 150, h - 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def _reliability_png(report: dict[str, Any], path: Path) -> None:
    """Reliability diagram of the final model's S_ML on held-out logged executions (bar = plans)."""
    import cv2

    cal = report.get("final_calibration")
    if not cal or not cal.get("bins"):
        return
    size, pad = 420, 60
    img = np.full((size + 2 * pad, size + 2 * pad, 3), 255, np.uint8)

    def px(x: float, y: float) -> tuple[int, int]:
        return int(pad + x * size), int(pad + (1 - y) * size)

    cv2.rectangle(img, px(0, 0), px(1, 1), (0, 0, 0), 1)
    cv2.line(img, px(0, 0), px(1, 1), (180, 180, 180), 1)
    top = max(b["count"] for b in cal["bins"])
    for b in cal["bins"]:
        cv2.rectangle(img, px(b["lo"], 0), px(b["hi"], 0.25 * b["count"] / top), (230, 210, 190), -1)
        cv2.circle(img, px(b["mean_score"], b["success_rate"]), 5, (200, 80, 0), -1)
    cv2.putText(img, f"Brier {cal['brier']:.3f}  ECE {cal['ece']:.3f}  n={cal['samples']}", (pad, pad - 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "mean S_ML in bin", (pad + 140, size + pad + 40), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "sampled share", (5, pad - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def _f0(value: float | None) -> str:
    return "" if value is None else f"{value:.0f}"


def render_markdown(report: dict[str, Any]) -> str:
    timing = ""
    if "cpu_s" in report:
        timing = (f" (this process {report['cpu_s']:.0f} CPU s, world workers {report['workers_cpu_s']:.0f} CPU s, "
                  f"{report['world_wait_s']:.0f} s waiting for worlds; load average "
                  f"{report['load_average_start'][0]:.1f} at the start, {report['load_average_end'][0]:.1f} at the end)")
    lines = ["# Fleet learning benchmark (issue 11)", "", f"`{report['command']}` — {report['wall_s']:.0f} s{timing}, "
             f"{report['gantries']} gantries, scenes at {report['scale']} scale", "",
             "| round | fleet learning % [95 % CI] | fleet geometric % | explored (success %) | vetoed | gate | "
             "served after | held-out hybrid % | held-out geometric % | compound h/g | crowded h/g | McNemar p |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    r0 = report["round0_heldout"]
    lines.append(f"| 0 | | | | | | {r0['model']} | {r0['all']['hybrid']:.1f} {r0['all']['hybrid_ci']} | "
                 f"{r0['all']['geometric']:.1f} | {r0['compound']['hybrid']:.1f}/{r0['compound']['geometric']:.1f} | "
                 f"{r0['crowded']['hybrid']:.1f}/{r0['crowded']['geometric']:.1f} | {r0['all']['paired']['p']:.3g} |")
    for r in report["rounds"]:
        if "heldout" not in r:
            lines.append(f"| {r['round']} | {r['fleet_success']:.1f} | | | | not trained: too few samples | | | | | | |")
            continue
        ev = r["heldout"]
        gate = "pass" if r["gate"]["passed"] else "reject"
        gate += f" (frozen {r['gate']['frozen_challenger']}/{r['gate']['frozen_champion']} of {r['gate']['frozen_n']}"
        dr = r["gate"]["ope"]
        if dr.get("dr_diff") is not None:
            gate += f"; DR Δ {dr['dr_diff']:+.3f} {[round(v, 3) for v in dr['dr_diff_ci']]}"
        gate += ")" + (" **rollback**" if r["rollback"] else "")
        lines.append(
            f"| {r['round']} | {r['fleet_success']:.1f} {r['fleet_success_ci']} | {r['fleet_geometric']:.1f} | "
            f"{r['explored']} ({_f0(r['explored_success'])}) | "
            f"{r['vetoed']} | {gate} | {r['served_after']} | {ev['all']['hybrid']:.1f} {ev['all']['hybrid_ci']} | "
            f"{ev['all']['geometric']:.1f} | {ev['compound']['hybrid']:.1f}/{ev['compound']['geometric']:.1f} | "
            f"{ev['crowded']['hybrid']:.1f}/{ev['crowded']['geometric']:.1f} | "
            f"{ev['all']['paired']['p']:.3g} ({ev['all']['paired']['wins']}:{ev['all']['paired']['losses']}) |")
    cal = report.get("final_calibration")
    if cal:
        lines += ["", f"Final model's S_ML on held-out logged executions: Brier {cal['brier']:.3f}, ECE {cal['ece']:.3f} "
                  f"({cal['samples']} plans, {cal['positives']} sampled)", "",
                  "| bin | count | mean S_ML | success rate |", "|---|---|---|---|"]
        lines += [f"| {b['lo']:.1f}–{b['hi']:.1f} | {b['count']:.0f} | {b['mean_score']:.3f} | {b['success_rate']:.3f} |"
                  for b in cal["bins"]]
    lines += ["", "Decisions (registry `decisions.jsonl`):", ""]
    for d in report["decisions"]:
        extra = "; ".join(d.get("reasons", [])) if d.get("reasons") else d.get("reason", "")
        lines.append(f"- {d['kind']} v{d['version']}: {extra}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.learning_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--plants", type=int, default=40, help="fresh plants per round, over all gantries")
    parser.add_argument("--gantries", type=int, default=2)
    parser.add_argument("--heldout", type=int, default=100, help="held-out plants (compound and crowded in turn)")
    parser.add_argument("--gate", type=int, default=20, help="plants of the gate's frozen simulated set")
    parser.add_argument("--veto", type=float, default=GraspConfig().cnn_leaf_veto,
                        help="leaf veto: S_ML below which a leaf is passed over (default: the grasp service's)")
    parser.add_argument("--epsilon", type=float, default=0.2)
    parser.add_argument("--budget", type=float, default=0.25)
    parser.add_argument("--teacher-weight", type=float, default=0.2)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--train-budget-s", type=float, default=90.0)
    parser.add_argument("--watch-worse-by", type=float, default=0.15)
    parser.add_argument("--watch-window", type=int, default=80)
    # One thread: on the shared 2 cores two torch threads ran training ~10x slower (PLATFORM.md).
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2,
                        help="processes rendering and perceiving worlds ahead of the loop (0: in-process)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder to keep rendered+perceived worlds in (a rerun reads them back)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/learning.json"))
    parser.add_argument("--replot", action="store_true", help="only redraw the .md and PNGs from --out's JSON")
    args = parser.parse_args(argv)
    if args.replot:
        report = json.loads(args.out.read_text(encoding="utf-8"))
        _write_outputs(report, args.out, json_too=False)
        return 0
    if min(args.rounds, args.plants, args.gantries, args.heldout, args.gate) < 1 or args.workers < 0:
        print("learning_bench: every count must be at least 1", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING)
    report = run(args)
    _write_outputs(report, args.out)
    print(render_markdown(report))
    return 0


def _write_outputs(report: dict[str, Any], out: Path, *, json_too: bool = True) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    if json_too:
        out.write_text(json.dumps(report, indent=1, default=str), encoding="utf-8")
    out.with_suffix(".md").write_text(render_markdown(report), encoding="utf-8")
    _png(report, out.with_name(out.stem + "_curve.png"))
    _reliability_png(report, out.with_name(out.stem + "_reliability.png"))


if __name__ == "__main__":
    sys.exit(main())
