"""The grasp planner: LeafScene → GraspPlan (leaf choice, candidates, CNN, fusion, validation, smoothing)."""

from __future__ import annotations

import logging
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.grasp.candidates import extract_patches, top_candidates
from services.grasp.cnn import GraspCNN
from services.grasp.config import GraspConfig
from services.grasp.corridor import VerticalEstimate, estimate_vertical
from services.grasp.decision import decide
from services.grasp.exploration import Explorer
from services.grasp.kalman import PointFilter
from services.grasp.leaf_selection import (
    LeafScore,
    eligible,
    graspable_area_mm2,
    leaf_solidity,
    pareto_front,
    score_leaves,
)
from services.grasp.score_maps import ScoreMaps, compute_score_maps
from services.grasp.validation import validate_point
from shared.plan import Candidate, Grasp, GraspPlan, GraspScores, LeafSummary
from shared.scene import LeafScene

__all__ = ["GraspPlanner", "PlanResult"]

logger = logging.getLogger(__name__)


@dataclass
class PlanResult:
    """The plan plus what the sample log keeps: every scored candidate's patch and pixel."""

    plan: GraspPlan
    patches: np.ndarray = field(default_factory=lambda: np.zeros((0, 9, 32, 32), np.float32))
    pixels: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int32))
    leaf_id: int | None = None
    chosen_index: int | None = None
    maps: ScoreMaps | None = None
    # Candidates that passed validation, in the fusion's order (the first is the greedy choice); all
    # of the planning leaf's with `validate_all`, else as many as exploration needs.
    valid_indices: list[int] = field(default_factory=list)
    propensity: float = 1.0  # of the executed candidate (services/grasp/exploration.py)
    action_probs: dict[int, float] = field(default_factory=dict)  # candidate index -> P(executed)
    choice: str = "greedy"


class GraspPlanner:
    def __init__(self, config: GraspConfig | None = None, cnn: GraspCNN | None = None,
                 explorer: Explorer | None = None) -> None:
        self.config = config or GraspConfig()
        self.cnn = cnn
        self.explorer = explorer or Explorer(self.config.exploration)
        self._filter = PointFilter(self.config.kalman_process_noise_m, self.config.kalman_measurement_noise_m)

    def with_config(self, config: GraspConfig) -> GraspPlanner:
        return GraspPlanner(config, self.cnn)

    def plan(self, scene: LeafScene, *, smooth_key: str | None = None, validate_all: bool = False) -> PlanResult:
        """Plan a grasp; `smooth_key` (a plant id) turns on temporal smoothing across calls;
        `validate_all` checks every candidate of the planning leaf (for offline evaluation: the
        executed choice is the same)."""
        t0 = time.perf_counter()
        cfg = self.config
        plan = GraspPlan(scene=scene.info.scene_id, plan_id=uuid.uuid4().hex[:16], cycle_id=scene.info.cycle_id,
                         plant_id=scene.info.plant_id, status="no_target", mode=cfg.mode,
                         model_version=self.cnn.version if self.cnn else None)
        result = PlanResult(plan)
        try:
            self._plan_into(scene, result, smooth_key, validate_all)
        finally:
            plan.timing_ms = {**scene.info.timing_ms, "grasp": (time.perf_counter() - t0) * 1000}
            plan.timing_ms["total"] = plan.timing_ms.get("total", 0.0) + plan.timing_ms["grasp"]
        logger.info("plan %s scene %s: %s leaf %s (%s)", plan.plan_id, plan.scene, plan.status, plan.leaf_id,
                    plan.reason or plan.decided_by)
        return result

    def _plan_into(self, scene: LeafScene, result: PlanResult, smooth_key: str | None, validate_all: bool) -> None:
        cfg, plan = self.config, result.plan
        calib = scene.info.calibration
        vertical = self._vertical(scene)
        plan.vertical = vertical.source
        approach = vertical.down_cam
        # Without a pose or a ground plane the descent may run 5–10 mm off the optical axis over its
        # height: every clearance grows by that much.
        extra_mm = cfg.no_pose_margin_mm if vertical.source == "camera_axis" else 0.0
        candidates_leaves = [leaf for leaf in scene.leaves if eligible(leaf, cfg, approach)]
        if not scene.leaves:
            plan.reason = "no leaves in view"
            return
        if not candidates_leaves:
            plan.reason = (f"no leaf of at least {cfg.min_leaf_area_cm2} cm² with enough depth and at most "
                           f"{cfg.max_leaf_tilt_deg:g}° from the vertical")
            return
        margin_mm = cfg.min_point_edge_mm + extra_mm
        room = {leaf.id: graspable_area_mm2(scene.labels, leaf, calib, margin_mm) for leaf in candidates_leaves}
        roomy = [leaf for leaf in candidates_leaves if room[leaf.id] >= max(cfg.min_graspable_area_mm2, 1e-9)]
        if not roomy:
            plan.reason = "; ".join(f"leaf {leaf.id}: too narrow (no lamina {margin_mm:g} mm inside its outline)"
                                    for leaf in candidates_leaves)
            return
        ranked = score_leaves(roomy, calib, cfg)
        if cfg.graspable_area_ref_mm2 > 0:
            ref = cfg.graspable_area_ref_mm2
            ranked.sort(key=lambda s: (-s.total * room[s.leaf.id] / (room[s.leaf.id] + ref), s.leaf.id))
        # Instances that look like several leaflets merged (not convex once the teeth are closed) go
        # after the convex ones, in their own order: a finger lands on the merged neighbour. Measured
        # down the ranking only until the leaves to try are found (the tail keeps its rank order).
        if cfg.min_leaf_solidity > 0:
            convex: list[LeafScore] = []
            passed_over: list[LeafScore] = []
            for s in ranked:
                if len(convex) == cfg.leaves_to_try:
                    break
                solid = leaf_solidity(scene.labels, s.leaf, calib, cfg.solidity_close_mm) >= cfg.min_leaf_solidity
                (convex if solid else passed_over).append(s)
            ranked = convex + passed_over + ranked[len(convex) + len(passed_over):]
        plan.leaves = [LeafSummary(id=s.leaf.id, score=s.total, centroid_m=s.leaf.centroid_m, area_cm2=s.leaf.area_cm2,
                                   pixels=s.leaf.pixels, touches_border=s.leaf.touches_border, clutter=s.clutter,
                                   distance=s.distance, visibility=s.visibility) for s in ranked]
        plan.pareto_front = pareto_front(ranked)
        reasons: list[str] = []
        fallback: tuple[Any, ...] | None = None
        for leaf_score in ranked[: cfg.leaves_to_try]:
            leaf = leaf_score.leaf
            maps = compute_score_maps(scene.depth_m, scene.labels, scene.stem_mask, leaf.id, leaf.bbox_px, calib,
                                      approach, cfg)
            need_mm = max(cfg.min_inscribed_radius_mm, cfg.min_point_edge_mm + extra_mm)
            if maps.inscribed_radius_mm < need_mm:
                reasons.append(f"leaf {leaf.id}: too narrow (deepest point {maps.inscribed_radius_mm:.1f} mm "
                               f"from its margin, needs {need_mm:g} mm)")
                continue
            # Depth perception filled (predicted, not measured) is no place for the fingers unless allowed.
            pixels = top_candidates(maps, cfg.candidates, cfg.candidate_separation_px,
                                    exclude=None if cfg.grasp_on_filled_depth else scene.depth_filled)
            if len(pixels) == 0:
                reasons.append(f"leaf {leaf.id}: no scored pixel")
                continue
            patches = extract_patches(maps, pixels, calib, cfg.patch_footprint_m)
            s_cv = maps.geometric[pixels[:, 1] - maps.y0, pixels[:, 0] - maps.x0]
            s_ml = self.cnn.predict(patches) if (self.cnn is not None and cfg.mode != "geometric") else None
            if s_ml is None and cfg.mode == "neural":
                plan.status, plan.error = "error", "mode neural needs a GraspPointCNN model"
                return
            decision = decide(s_cv, s_ml, cfg)
            order = np.argsort(-decision.scores, kind="stable")
            cands = [Candidate(pixel=(int(p[0]), int(p[1])), geometric=float(s_cv[i]),
                               cnn=None if s_ml is None else float(s_ml[i]),
                               confidence=None if decision.confidences is None else float(decision.confidences[i]),
                               weight=float(decision.weights[i]), score=float(decision.scores[i]))
                     for i, p in enumerate(pixels)]
            # Validate in the fusion's order until exploration has its top-k (1 when it is off).
            wanted = len(order) if validate_all else self.explorer.wanted
            valid: list[int] = []
            for i in order:
                if len(valid) >= wanted:
                    break
                u, v = int(pixels[i, 0]), int(pixels[i, 1])
                point = self._point(scene, u, v)
                edge_mm = float(maps.edge_mm[v - maps.y0, u - maps.x0])
                need_mm = cfg.min_point_edge_mm + extra_mm
                if edge_mm < need_mm:
                    cands[i].rejected = f"{edge_mm:.1f} mm from the leaf's outline, needs {need_mm:g} mm"
                    cands[i].validated = False
                    continue
                cos_tilt = float(maps.maps["approach_normal"][v - maps.y0, u - maps.x0])
                tilt_deg = float(np.degrees(np.arccos(min(1.0, max(0.0, cos_tilt)))))
                if tilt_deg > cfg.max_point_tilt_deg:
                    cands[i].rejected = f"lamina {tilt_deg:.0f}° from the vertical, at most {cfg.max_point_tilt_deg:g}°"
                    cands[i].validated = False
                    continue
                why = validate_point((u, v), point, leaf.id, scene.depth_m, scene.labels, scene.stem_mask, calib, cfg,
                                     down_cam=approach, extra_margin_mm=extra_mm,
                                     midrib_angle_rad=leaf.axis_angle_rad)
                if why:
                    cands[i].rejected = why
                    cands[i].validated = False
                    continue
                cands[i].validated = True
                valid.append(int(i))
            if valid:
                # The learned leaf veto (issue 11): a calibrated S_ML this low on the leaf's best
                # validated point says the leaf itself fails (a rachis under a finger, a double
                # leaf); the next ranked leaf is tried, and this one kept as the fallback.
                veto = cfg.cnn_leaf_veto
                if (veto > 0 and s_ml is not None and cfg.mode == "hybrid" and float(s_ml[valid[0]]) < veto):
                    reasons.append(f"leaf {leaf.id}: CNN predicts failure (S_ML {float(s_ml[valid[0]]):.2f} < {veto:g})")
                    if fallback is None:
                        fallback = (leaf, maps, pixels, patches, s_cv, s_ml, decision, cands, valid)
                    continue
                self._commit(scene, result, smooth_key, approach, leaf, maps, pixels, patches, s_cv, s_ml, decision,
                             cands, valid)
                if reasons:  # leaves vetoed or refused before this one: say so
                    plan.reason = "; ".join(reasons)
                return
            reasons.append(f"leaf {leaf.id}: every candidate failed validation ({cands[int(order[0])].rejected})")
            plan.candidates = cands
        if fallback is not None:
            self._commit(scene, result, smooth_key, approach, *fallback)
            result.plan.reason = "; ".join(reasons)
            return
        plan.reason = "; ".join(reasons)

    def _commit(self, scene: LeafScene, result: PlanResult, smooth_key: str | None, approach: np.ndarray,
                leaf: Any, maps: ScoreMaps, pixels: np.ndarray, patches: np.ndarray, s_cv: np.ndarray,
                s_ml: np.ndarray | None, decision: Any, cands: list[Candidate], valid: list[int]) -> None:
        """Execute one of the leaf's validated candidates (exploration picks which) into the plan."""
        plan = result.plan
        choice = self.explorer.choose(len(valid[: self.explorer.wanted]))
        i = valid[choice.position]
        u, v = int(pixels[i, 0]), int(pixels[i, 1])
        point = self._point(scene, u, v)
        raw = point.copy()
        if smooth_key is not None:
            point = self._filter.update(smooth_key, point)
        plan.status, plan.leaf_id, plan.decided_by = "ok", leaf.id, decision.decided_by
        plan.grasp = Grasp(
            pixel=(float(u), float(v)),
            point_m=(float(point[0]), float(point[1]), float(point[2])),
            approach=(float(approach[0]), float(approach[1]), float(approach[2])),
            score=float(decision.scores[i]),
            scores=GraspScores(geometric=float(s_cv[i]), cnn=None if s_ml is None else float(s_ml[i]),
                               cnn_confidence=None if decision.confidences is None
                               else float(decision.confidences[i]),
                               cnn_weight=float(decision.weights[i])),
            leaf_axis_rad=leaf.axis_angle_rad,
            point_raw_m=(float(raw[0]), float(raw[1]), float(raw[2])) if smooth_key is not None else None,
        )
        plan.candidates = cands
        plan.choice, plan.propensity = choice.policy, choice.propensity
        result.patches, result.pixels, result.leaf_id, result.chosen_index = patches, pixels, leaf.id, int(i)
        result.maps = maps
        result.valid_indices, result.propensity, result.choice = valid, choice.propensity, choice.policy
        result.action_probs = {valid[k]: p for k, p in enumerate(choice.probabilities)}

    def _vertical(self, scene: LeafScene) -> VerticalEstimate:
        """The gantry's vertical in the camera frame: from the pose when the camera reports one."""
        if scene.info.camera_pose is not None:
            down = scene.info.approach_in_camera()
            tilt = float(np.degrees(np.arccos(np.clip(down[2], -1.0, 1.0))))
            return VerticalEstimate(down, "pose", tilt)
        if self.config.estimate_vertical:
            return estimate_vertical(scene.depth_m, scene.labels, scene.stem_mask, scene.info.calibration)
        return VerticalEstimate(np.array([0.0, 0.0, 1.0]), "camera_axis", 0.0, 0.0)

    @staticmethod
    def _point(scene: LeafScene, u: int, v: int) -> np.ndarray:
        calib = scene.info.calibration
        z = float(scene.depth_m[v, u])
        if not np.isfinite(z):
            # The candidate's own pixel may be a stereo hole: use the leaf's depth around it.
            win = scene.depth_m[max(0, v - 3): v + 4, max(0, u - 3): u + 4]
            lab = scene.labels[max(0, v - 3): v + 4, max(0, u - 3): u + 4] == scene.labels[v, u]
            vals = win[lab & np.isfinite(win)]
            z = float(np.median(vals)) if vals.size else float("nan")
        return np.array([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z])
