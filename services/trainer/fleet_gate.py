"""The release gate of issue 11, one for the trainer service's training jobs and the fleet learning
benchmark: a challenger is released only if it is no worse than the champion

(a) on a frozen simulated set, plant for plant: each plant rendered, perceived and planned with the
    grasp service's own planner, the plan executed by the grasp physics (`services.sim`), and
(b) off-policy on held-out logged outcomes: the doubly robust difference (challenger − champion) of
    the two greedy policies replayed on logged plans, with its 95 % bootstrap interval
    (`services.trainer.offpolicy`).

Both the job (`services.trainer.jobs`) and `bench/learning_bench.py` call `decide_release`; the
decision carries every number, and the caller records it in the registry.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel

from services.grasp.config import GraspConfig
from services.grasp.decision import decide
from services.grasp.planner import GraspPlanner, PlanResult
from services.sim.physics_truth import PhysicsTruth, physics_truth_from_scene
from services.trainer.offpolicy import (
    LoggedPlan,
    Policy,
    PolicyComparison,
    calibration,
    fusion_policy,
    off_policy_compare,
    release_gate,
)
from services.trainer.site_dataset import LoggedOutcome
from shared.scene import LeafScene

if TYPE_CHECKING:
    from services.grasp.cnn import GraspCNN
    from shared.calibration import StereoCalibration

__all__ = ["LEVELS", "GateWorld", "ReleaseDecision", "ScoreCache", "decide_release", "execute", "frozen_successes",
           "greedy_policy", "level_of", "logged_plan", "make_world"]

LEVELS = ("compound", "crowded")  # the plants learning has to get right (issue 11), in turn by seed
_CACHE_VERSION = 2  # of the pickled worlds: 2 since PhysicsTruth moved to services.sim.physics_truth
_AS_LEVEL: Any = object()  # make_world's default difficulty: the level's own name


def level_of(seed: int) -> str:
    return LEVELS[seed % len(LEVELS)]


@dataclass
class GateWorld:
    """One simulated plant as perception saw it, with what the grasp physics needs to judge a plan."""

    name: str
    level: str
    scene: LeafScene
    physics: PhysicsTruth


def make_world(seed: int, perception: Any, calibration_: StereoCalibration, cache: Path | None = None, *,
               level: str | None = None, difficulty: Any = _AS_LEVEL, pose_reported: bool = True) -> GateWorld:
    """Render (the scene generator at `calibration_`'s resolution), perceive and sample the world's
    surfaces; with `cache`, a world made before (same seed, level, resolution) is read back (a
    local pickle this code wrote itself, never a download). `level` names the world (default
    `level_of(seed)`); `difficulty` is the generator's (default the level's name; None: by seed);
    `pose_reported`: whether perception is given the camera pose."""
    level = level_of(seed) if level is None else level
    path = None if cache is None else cache / f"{seed}_{level}_{calibration_.width}_v{_CACHE_VERSION}.pkl"
    if path is not None and path.exists():
        with open(path, "rb") as fh:
            world: GateWorld = pickle.load(fh)
        return world
    from services.sim.scenes import generate_scene

    generated = generate_scene(seed, level if difficulty is _AS_LEVEL else difficulty, calibration_)
    scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr, generated.calibration,
                                scene_id=generated.name, plant_id=generated.name,
                                camera_pose=generated.camera_pose if pose_reported else None)
    world = GateWorld(generated.name, level, scene, physics_truth_from_scene(generated))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")  # world workers are processes
        with open(tmp, "wb") as fh:
            pickle.dump(world, fh, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)
    return world


def execute(world: GateWorld, planner: GraspPlanner) -> tuple[bool, str, PlanResult]:
    """(success, reason, PlanResult) of one plan executed in the world by the grasp physics."""
    result = planner.plan(world.scene, validate_all=True)
    g = result.plan.grasp
    if result.plan.status != "ok" or g is None:
        return False, "no_target", result
    if not np.all(np.isfinite(np.asarray(g.point_m, np.float64))):
        return False, "depth", result
    check = world.physics.check_plan(g.point_m, g.leaf_axis_rad)
    return check.success, "sampled" if check.success else (check.rule or "failed"), result


def frozen_successes(worlds: Sequence[GateWorld], cnn: GraspCNN | None, cfg: GraspConfig) -> list[bool]:
    """Greedy (no exploration) success of the planner with `cnn` on every frozen plant."""
    planner = GraspPlanner(cfg.model_copy(update={"exploration": cfg.exploration.model_copy(
        update={"policy": "off"})}), cnn)
    return [execute(w, planner)[0] for w in worlds]


def logged_plan(o: LoggedOutcome) -> LoggedPlan:
    return LoggedPlan(plan_id=o.plan_id, plant=o.plant, patches=o.patches, geometric=o.geometric, valid=o.valid,
                      executed=o.executed, propensity=o.propensity, reward=o.reward, reason=o.reason)


@dataclass
class ScoreCache:
    """S_ML of a model on a logged plan's candidates, computed once per (model, plan)."""

    scores: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)

    def of(self, cnn: GraspCNN | None, plan: LoggedPlan) -> np.ndarray | None:
        if cnn is None:
            return None
        key = (cnn.version, plan.plan_id)
        if key not in self.scores:
            self.scores[key] = cnn.predict(plan.patches)
        return self.scores[key]


def greedy_policy(cnn: GraspCNN | None, cfg: GraspConfig, scores: ScoreCache) -> Policy:
    """The grasp service's greedy choice on a logged leaf with `cnn` (fusion, then the leaf veto)."""
    def decide_fn(s_cv: np.ndarray, s_ml: np.ndarray | None) -> np.ndarray:
        return decide(s_cv, s_ml, cfg).scores
    return fusion_policy(lambda p: scores.of(cnn, p), decide_fn, cfg.cnn_leaf_veto)


class ReleaseDecision(BaseModel):
    """The gate's verdict and every number it rests on (the job record and the registry keep it)."""

    passed: bool
    reasons: list[str]
    challenger: str
    champion: str | None  # the champion's model version (None: judged against frozen geometric)
    champion_version: int | None = None  # its registry version, where the caller knows it
    frozen_n: int
    frozen_challenger: int
    frozen_champion: int
    frozen_tolerance: int
    holdout_plans: int
    ope: PolicyComparison | None = None
    reward_baseline: float | None = None  # the DR reward model's constant (see `decide_release`)
    calibration_brier: float | None = None  # challenger's S_ML on the held-out executed candidates
    calibration_ece: float | None = None

    def numbers(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude={"passed", "reasons"})


def decide_release(challenger: GraspCNN, champion: GraspCNN | None, frozen_worlds: Sequence[GateWorld],
                   holdout: Sequence[LoggedPlan], cfg: GraspConfig, *, reward_baseline: float | None = None,
                   frozen_tolerance: int = 0, seed: int = 0, resamples: int = 1000,
                   frozen_cache: dict[str, list[bool]] | None = None,
                   scores: ScoreCache | None = None) -> ReleaseDecision:
    """Judge `challenger` against `champion` (None: the geometric planner) by both tests.

    The DR estimate's reward model is one constant (`reward_baseline`, default the held-out logged
    success rate) for every action, passing a leaf included: neutral between the two policies, the
    importance-weighted correction on the plans where a policy repeats the logged choice does the
    rest. `frozen_cache` keeps each model's frozen-set results by version (a champion is judged once)."""
    scores = scores or ScoreCache()
    frozen_cache = {} if frozen_cache is None else frozen_cache

    def frozen(cnn: GraspCNN | None) -> list[bool]:
        key = cnn.version if cnn is not None else "geometric"
        if key not in frozen_cache:
            frozen_cache[key] = frozen_successes(frozen_worlds, cnn, cfg)
        return frozen_cache[key]

    frozen_c, frozen_k = frozen(challenger), frozen(champion)
    base = reward_baseline if reward_baseline is not None else (
        float(np.mean([p.reward for p in holdout])) if holdout else 0.5)

    def q(_plan: LoggedPlan, _action: int) -> float:
        return base

    ope = (off_policy_compare(holdout, greedy_policy(challenger, cfg, scores), greedy_policy(champion, cfg, scores),
                              q, resamples=resamples, seed=seed) if holdout else None)
    passed, reasons = release_gate(frozen_c, frozen_k, ope, frozen_tolerance=frozen_tolerance)
    if not holdout:
        reasons.append("no held-out logged plans with a known candidate set: off-policy test not run")
    cal = calibration([float(scores.of(challenger, p)[p.executed]) for p in holdout],  # type: ignore[index]
                      [p.reward for p in holdout])
    return ReleaseDecision(passed=passed, reasons=reasons, challenger=challenger.version,
                           champion=champion.version if champion is not None else None, frozen_n=len(frozen_worlds),
                           frozen_challenger=int(sum(frozen_c)), frozen_champion=int(sum(frozen_k)),
                           frozen_tolerance=frozen_tolerance, holdout_plans=len(holdout), ope=ope,
                           reward_baseline=base, calibration_brier=cal.brier, calibration_ece=cal.ece)
