"""The grasp-success judge and the paper's metrics, computed from simulator ground truth only.

Nothing here reads perception output: a planned grasp is a pixel plus a camera-frame point (and
the midrib's image angle, which sets the wrist yaw). Two yardsticks (`JudgeMode`):

- ``physics`` (the truth): the scene's world and camera extrinsics turn the plan into the tool's
  descent along the gantry's true vertical, and `services.sim.grasp_physics` — the same code the
  simulated greenhouse's gripper closes with — decides it against every surface of the world,
  visible or not; thresholds from its `EndEffector`;
- ``image`` (the old judge, kept so the same planner's numbers can be shown under both): the GT
  maps of the rendered left view at the pixel, blocking checked in the image footprint at the
  target's depth, thresholds `JudgeThresholds` (a 6 mm edge margin).

The metric rules (FAS, ECH, the expert point) come from the paper's §4 (`MetricRules`).
"""

from __future__ import annotations

import inspect
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.sim.grasp_physics import EndEffector
from services.sim.physics_truth import PhysicsTruth, physics_truth_from_scene

if TYPE_CHECKING:
    from services.sim.plant import LeafSpec
    from services.sim.render import CameraExtrinsics
    from services.sim.scenes import GeneratedScene
    from shared.calibration import StereoCalibration

__all__ = [
    "FAILURE_REASONS",
    "JUDGE_MODES",
    "JudgeMode",
    "PhysicsTruth",
    "physics_truth_from_scene",
    "judge_physics",
    "JudgeThresholds",
    "MetricRules",
    "LeafTruth",
    "GroundTruth",
    "Verdict",
    "ExpertPoint",
    "judge_grasp",
    "expert_point",
    "edge_case_kinds",
    "truth_from_scene",
    "Oracle",
    "scene_oracle",
    "judge_record",
    "GraspRecord",
    "MethodMetrics",
    "aggregate",
    "bootstrap_ci",
    "paired_comparison",
    "criteria_markdown",
]

FailureReason = Literal["blocked", "double", "miss", "edge", "stem", "tilt", "curl", "depth"]
# The physics' rules in its order; the image judge uses a subset (no double, no curl).
FAILURE_REASONS: tuple[str, ...] = ("blocked", "double", "miss", "edge", "stem", "tilt", "curl", "depth")
JudgeMode = Literal["image", "physics"]
JUDGE_MODES: tuple[JudgeMode, ...] = ("physics", "image")


class JudgeThresholds(BaseModel):
    """The IMAGE judge's thresholds (the old yardstick, kept for comparison; the truth is
    `services.sim.grasp_physics.EndEffector`), from the end effector of the paper (§4.1.1).

    The paper's end effector has two lateral grippers closed by a Dynamixel, a vertical stepper
    lowering a microneedle array, and a 1440×1080 stereo pair with an 80 mm baseline. It prints
    no finger dimensions, so these are the assumed ones, all in one place:
      * jaw opening 30 mm (the fingers sweep a disc of radius 15 mm around the point, whatever
        their yaw; the planner's corridor radius is the same 15 mm),
      * finger (pad) width 10 mm,
      * slot depth 12 mm (the vertical room between the fingers' lower lip and the needle guide
        in which the lamina must lie when the fingers close),
      * microneedle array 6 × 6 mm (half-diagonal 4.2 mm), gantry + calibration error ≈ 2 mm.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    depth_tolerance_mm: float = Field(6.0, gt=0, description=(
        "|planned Z − GT Z| at the pixel: half the 12 mm slot. Off by more, the lamina is above or below "
        "the slot when the fingers close. At 0.4 m this is ≈ 4 px of disparity (Z²/(f·b) = 1.5 mm/px with "
        "f = 1300 px, b = 80 mm), far beyond stereo noise: failing it means the depth was of another surface."))
    min_edge_mm: float = Field(6.0, gt=0, description=(
        "GT distance to the leaf's true outline: the 6 × 6 mm needle array's half-diagonal (4.2 mm) plus "
        "≈ 2 mm positioning error, so every needle pierces lamina; closer, the paper's tearing/slipping "
        "failures at the margin."))
    min_stem_mm: float = Field(10.0, gt=0, description=(
        "GT distance to the nearest visible stem/petiole/rachis: one finger width. A stem that close lies "
        "between the pads whichever way they close and takes the clamping force (the Dynamixel stalls on "
        "the stem and reports a 'held' that holds no lamina), and the needle may hit it."))
    max_tilt_deg: float = Field(22.0, gt=0, lt=90, description=(
        "angle between the GT surface normal and the vertical approach: over the 30 mm jaw opening a "
        "surface tilted θ rises 30·tanθ, which must fit the 12 mm slot: θ ≤ atan(12/30) ≈ 22°. Steeper, "
        "the fingers push the lamina away instead of taking it into the slot (the paper's flatness and "
        "approach failures)."))
    footprint_radius_mm: float = Field(15.0, gt=0, description=(
        "the fingers' footprint around the point (half the 30 mm jaw opening): what the open fingers "
        "descend onto."))
    blocked_margin_mm: float = Field(6.0, ge=0, description=(
        "another leaf or a stem this much above the target surface (GT depth) inside the footprint is "
        "above the slot's upper edge when the lamina is centred (half the slot), so the fingers hit it "
        "first."))
    blocked_min_area_mm2: float = Field(10.0, ge=0, description=(
        "blocking surface area (mm², at its own depth) inside the footprint that counts: ≈ a 3 × 3 mm "
        "patch. Smaller slivers (a serration tooth, a leaf tip) are brushed aside by a descending finger; "
        "a 2 mm petiole across 5 mm of the footprint already counts."))


def _image_prefilter(ee: EndEffector) -> JudgeThresholds:
    """The image maps' cheap checks with the physics' thresholds: the expert search's first cut
    before the physics decides (nothing the physics refuses passes, hidden stems aside)."""
    return JudgeThresholds(depth_tolerance_mm=ee.depth_tolerance_mm, min_edge_mm=ee.edge_margin_mm,
                           min_stem_mm=ee.stem_clearance_mm, max_tilt_deg=ee.max_tilt_deg,
                           footprint_radius_mm=ee.jaw_opening_m / 2 * 1000.0)


class MetricRules(BaseModel):
    """The paper's metric definitions (§4.1.3) made computable on ground truth."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fas_midrib_mm: float = Field(5.0, gt=0, description="FAS: within this of the midrib (paper: 5 mm)")
    fas_edge_mm: float = Field(10.0, gt=0, description="FAS: at least this from the edge (paper: 10 mm)")
    expert_midrib_band_mm: float = Field(1.5, gt=0, description=(
        "expert point: 'on the midrib' = GT distance to the midrib at most this (the midrib of a tomato "
        "or soybean leaf is 2–3 mm wide)"))
    expert_grid_mm: float = Field(1.0, gt=0, description="expert search grid spacing on the leaf")
    occluded_visible_share: float = Field(0.6, gt=0, le=1, description=(
        "ECH 'heavily occluded': visible pixels below this share of the leaf's full projected size"))
    irregular_shapes: tuple[str, ...] = Field(("lanceolate",), description=(
        "ECH 'irregular': these shapes, and every leaflet of a compound leaf"))
    tilted_deg: float = Field(30.0, gt=0, lt=90, description=(
        "ECH 'non-standard orientation': median GT normal tilt over the leaf's visible pixels above this"))


@dataclass(frozen=True)
class LeafTruth:
    """Per-leaf facts the metrics need beyond the maps."""

    leaf_id: int
    shape: str = "ovate"
    compound: bool = False
    visible_px: int = 0
    full_px: int = 0  # pixels the leaf would cover alone (inside the image); 0 = unknown
    median_tilt_deg: float = 0.0

    @property
    def visible_share(self) -> float:
        return min(1.0, self.visible_px / self.full_px) if self.full_px > 0 else 1.0


@dataclass
class GroundTruth:
    """GT maps of one rendered left view (camera frame) plus the vertical approach direction."""

    labels: np.ndarray  # uint16 (H, W), leaf instance of the visible surface, 0 otherwise
    depth_m: np.ndarray  # float32 (H, W)
    stem_mask: np.ndarray  # bool (H, W)
    normals: np.ndarray  # float32 (H, W, 3), unit, facing the camera
    edge_mm: np.ndarray  # float32 (H, W), NaN off leaves
    midrib_mm: np.ndarray  # float32 (H, W), NaN off leaves
    points_m: np.ndarray  # float32 (H, W, 3)
    fx: float
    approach: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # descent, camera frame
    leaves: dict[int, LeafTruth] = field(default_factory=dict)
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.approach, np.float64)
        self.approach = a / np.linalg.norm(a)
        present = np.bincount(self.labels.ravel())
        for leaf_id in np.flatnonzero(present[1:]) + 1:
            lid = int(leaf_id)
            base = self.leaves.get(lid, LeafTruth(lid))
            tilt = float(np.median(self.tilt_deg[self.labels == lid]))
            self.leaves[lid] = LeafTruth(lid, base.shape, base.compound, int(present[lid]), base.full_px, tilt)

    @property
    def tilt_deg(self) -> np.ndarray:
        """Per-pixel angle between the surface normal and the (reversed) approach direction."""
        if "tilt" not in self._cache:
            cos = np.abs(self.normals @ (-self.approach).astype(np.float32))
            self._cache["tilt"] = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))).astype(np.float32)
        return self._cache["tilt"]

    @property
    def stem_mm(self) -> np.ndarray:
        """Per-pixel image distance to the nearest visible stem pixel, in mm at that pixel's depth."""
        if "stem_mm" not in self._cache:
            if self.stem_mask.any():
                d_px = cv2.distanceTransform((~self.stem_mask).astype(np.uint8), cv2.DIST_L2, 5)
            else:
                d_px = np.full(self.labels.shape, 1e6, np.float32)
            self._cache["stem_mm"] = (d_px * self.depth_m / self.fx * 1000.0).astype(np.float32)
        return self._cache["stem_mm"]

    def nearest_leaf(self, u: int, v: int) -> int | None:
        """The GT leaf at (u, v), or the one whose visible pixels are nearest to it."""
        lab = int(self.labels[v, u])
        if lab:
            return lab
        if "nearest" not in self._cache:
            if not self.labels.any():
                return None
            _, idx = cv2.distanceTransformWithLabels((self.labels == 0).astype(np.uint8), cv2.DIST_L2, 5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
            ys, xs = np.nonzero(self.labels)
            lut = np.zeros(idx.max() + 1, np.int32)
            lut[idx[ys, xs]] = self.labels[ys, xs]
            self._cache["nearest"] = lut[idx]
        return int(self._cache["nearest"][v, u]) or None

    def px_per_mm(self, depth_m: float) -> float:
        return self.fx / (depth_m * 1000.0)


class Verdict(BaseModel):
    """The judge's decision on one grasp, with the measurements that decided it (GT, mm / degrees)."""

    success: bool
    reason: FailureReason | None = None
    leaf_id: int | None = None
    depth_error_mm: float | None = None
    edge_mm: float | None = None
    stem_mm: float | None = None
    tilt_deg: float | None = None
    blocked_area_mm2: float | None = None
    curl_mm: float | None = None
    detail: str | None = None  # the physics' sentence
    mode: JudgeMode = "image"


def _blocked_area_mm2(truth: GroundTruth, u: int, v: int, leaf_id: int, z_m: float, th: JudgeThresholds) -> float:
    r = int(math.ceil(th.footprint_radius_mm * truth.px_per_mm(z_m)))
    h, w = truth.labels.shape
    x0, x1, y0, y1 = max(0, u - r), min(w, u + r + 1), max(0, v - r), min(h, v + r + 1)
    yy, xx = np.ogrid[y0:y1, x0:x1]
    disc = (xx - u) ** 2 + (yy - v) ** 2 <= r * r
    lab = truth.labels[y0:y1, x0:x1]
    z = truth.depth_m[y0:y1, x0:x1]
    other = ((lab != leaf_id) & (lab != 0)) | truth.stem_mask[y0:y1, x0:x1]
    above = disc & other & (z < z_m - th.blocked_margin_mm / 1000.0)
    # Each blocking pixel's area at its own depth (mm²).
    return float(np.sum((z[above] * 1000.0 / truth.fx) ** 2))


def judge_grasp(truth: GroundTruth, pixel: tuple[float, float], point_m: Sequence[float],
                thresholds: JudgeThresholds | None = None) -> Verdict:
    """Would the end effector take a sample at `pixel` (u, v) aimed at `point_m` (camera frame, m)?

    Checks, in order: the point is on a leaf (a stem pixel is "stem", nothing is "miss"), at the
    leaf's true depth ("depth"), away from the true outline ("edge") and from stems ("stem"), on a
    surface flat enough for the vertical approach ("tilt"), and nothing sits above it inside the
    fingers' footprint ("blocked").
    """
    th = thresholds or JudgeThresholds()
    h, w = truth.labels.shape
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    if not (0 <= u < w and 0 <= v < h):
        return Verdict(success=False, reason="miss")
    if truth.stem_mask[v, u]:
        return Verdict(success=False, reason="stem", stem_mm=0.0)
    leaf_id = int(truth.labels[v, u])
    if leaf_id == 0:
        return Verdict(success=False, reason="miss")
    z_gt = float(truth.depth_m[v, u])
    z_plan = float(point_m[2])
    depth_err = abs(z_plan - z_gt) * 1000.0 if math.isfinite(z_plan) else math.inf
    edge, stem = float(truth.edge_mm[v, u]), float(truth.stem_mm[v, u])
    tilt = float(truth.tilt_deg[v, u])
    out = Verdict(success=False, leaf_id=leaf_id, depth_error_mm=depth_err, edge_mm=edge, stem_mm=stem, tilt_deg=tilt)
    if not depth_err <= th.depth_tolerance_mm:
        out.reason = "depth"
    elif edge < th.min_edge_mm:
        out.reason = "edge"
    elif stem < th.min_stem_mm:
        out.reason = "stem"
    elif tilt > th.max_tilt_deg:
        out.reason = "tilt"
    else:
        out.blocked_area_mm2 = _blocked_area_mm2(truth, u, v, leaf_id, z_gt, th)
        if out.blocked_area_mm2 > th.blocked_min_area_mm2:
            out.reason = "blocked"
        else:
            out.success = True
    return out


def judge_physics(physics: PhysicsTruth, point_m: Sequence[float], leaf_axis_rad: float = 0.0) -> Verdict:
    """Would the end effector take a sample executing a plan at `point_m` (camera frame, m) with the
    midrib at `leaf_axis_rad` in the image? Decided by the grasp physics along the true vertical."""
    if not np.all(np.isfinite(np.asarray(point_m, np.float64))):
        return Verdict(success=False, reason="depth", detail="the plan's point is not finite", mode="physics")
    check = physics.check_plan(point_m, leaf_axis_rad)
    depth_err = None if check.lamina_height_mm is None else \
        abs(check.lamina_height_mm - physics.end_effector.grasp_depth_m * 1000.0)
    return Verdict(success=check.success, reason=None if check.success else check.rule,  # type: ignore[arg-type]
                   leaf_id=check.leaf_id, depth_error_mm=depth_err, edge_mm=check.edge_mm, stem_mm=check.stem_mm,
                   tilt_deg=check.tilt_deg, blocked_area_mm2=check.blocked_area_mm2, curl_mm=check.curl_mm,
                   detail=check.reason, mode="physics")


class ExpertPoint(BaseModel):
    """Where a horticulturist would grasp one leaf (GT), and whether the judge accepts it."""

    leaf_id: int
    pixel: tuple[int, int]
    point_m: tuple[float, float, float]
    edge_mm: float
    midrib_mm: float
    passes: bool


_MAX_BLOCK_CHECKS = 3000  # per leaf: bounds the worst case of a leaf buried under others


def expert_point(truth: GroundTruth, leaf_id: int, thresholds: JudgeThresholds | None = None,
                 rules: MetricRules | None = None, *, accept: Callable[[int, int], bool] | None = None,
                 max_checks: int | None = None) -> ExpertPoint | None:
    """The expert grasp point of a GT leaf: on the midrib where the leaf is widest, if graspable.

    Among the leaf's visible pixels (on a grid of `expert_grid_mm`) that pass the judge at their
    own GT depth: the one on the midrib band (midrib_mm ≤ band) with the largest edge_mm; when no
    midrib point passes, the passing point nearest the midrib (ties: widest); when nothing passes,
    the midrib point with the largest edge_mm (passes=False). None for a leaf with no visible pixel.
    """
    th, rl = thresholds or JudgeThresholds(), rules or MetricRules()
    mask = truth.labels == leaf_id
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return None
    z_med = float(np.median(truth.depth_m[ys, xs]))
    step = max(1, int(round(rl.expert_grid_mm * truth.px_per_mm(z_med))))
    on_grid = (ys % step == 0) & (xs % step == 0)
    ys, xs = ys[on_grid], xs[on_grid]
    if xs.size == 0:
        ys, xs = np.nonzero(mask)
    edge, mid = truth.edge_mm[ys, xs], truth.midrib_mm[ys, xs]
    cheap = (~truth.stem_mask[ys, xs]) & (edge >= th.min_edge_mm) & (truth.stem_mm[ys, xs] >= th.min_stem_mm) \
        & (truth.tilt_deg[ys, xs] <= th.max_tilt_deg)
    band = mid <= rl.expert_midrib_band_mm
    first = np.flatnonzero(cheap & band)
    first = first[np.argsort(-edge[first], kind="stable")]
    rest = np.flatnonzero(cheap & ~band)
    rest = rest[np.lexsort((-edge[rest], mid[rest]))]

    def make(k: int, passes: bool) -> ExpertPoint:
        y, x = int(ys[k]), int(xs[k])
        p = truth.points_m[y, x]
        return ExpertPoint(leaf_id=leaf_id, pixel=(x, y), point_m=(float(p[0]), float(p[1]), float(p[2])),
                           edge_mm=float(edge[k]), midrib_mm=float(mid[k]), passes=passes)

    if accept is None:
        def accept(x: int, y: int) -> bool:
            return _blocked_area_mm2(truth, x, y, leaf_id, float(truth.depth_m[y, x]), th) <= th.blocked_min_area_mm2
    for k in np.concatenate([first, rest])[:max_checks or _MAX_BLOCK_CHECKS]:
        y, x = int(ys[k]), int(xs[k])
        if accept(x, y):
            return make(int(k), True)
    # Nothing graspable: still say where an expert would aim (the widest midrib point, or nearest it).
    order = np.lexsort((-edge, np.where(band, 0.0, mid)))
    return make(int(order[0]), False)


def edge_case_kinds(leaf: LeafTruth, rules: MetricRules | None = None) -> list[str]:
    """Which ECH edge cases a GT leaf is: "occluded", "irregular", "tilted" (empty: a standard leaf)."""
    rl = rules or MetricRules()
    kinds = []
    if leaf.visible_share < rl.occluded_visible_share:
        kinds.append("occluded")
    if leaf.compound or leaf.shape in rl.irregular_shapes:
        kinds.append("irregular")
    if leaf.median_tilt_deg > rl.tilted_deg:
        kinds.append("tilted")
    return kinds


def _projected_px(spec: LeafSpec, cam: CameraExtrinsics, calib: StereoCalibration) -> int:
    """Pixels of the left image one leaf would cover alone: its surface sampled at ≈ 1.4 px and closed."""
    from services.sim.plant import sample_leaf

    near = float(cam.centre_m[2]) - (spec.base_m[2] + 0.6 * spec.length_m)
    xyz = cam.to_camera(sample_leaf(spec, 1.4 * max(near, 0.08) / calib.fx, colour=False).xyz)
    xyz = xyz[xyz[:, 2] > 0.02]
    u = np.rint(calib.fx * xyz[:, 0] / xyz[:, 2] + calib.cx).astype(np.int64)
    v = np.rint(calib.fy * xyz[:, 1] / xyz[:, 2] + calib.cy).astype(np.int64)
    if u.size == 0:
        return 0
    # Splat into the leaf's own crop (2 px margin) and close the sampling gaps; clip to the frame.
    x0, y0 = int(u.min()) - 2, int(v.min()) - 2
    splat = np.zeros((int(v.max()) - y0 + 3, int(u.max()) - x0 + 3), np.uint8)
    splat[v - y0, u - x0] = 1
    crop = cv2.morphologyEx(splat, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    ys = np.arange(crop.shape[0]) + y0
    xs = np.arange(crop.shape[1]) + x0
    rows = (ys >= 0) & (ys < calib.height)
    cols = (xs >= 0) & (xs < calib.width)
    return int(crop[np.ix_(rows, cols)].sum())


def truth_from_scene(scene: GeneratedScene) -> GroundTruth:
    """GT of a generated scene: its maps, the true vertical in the camera frame, per-leaf facts.

    A leaf's full projected size is its own surface splatted alone into the left image (inside
    the frame, so the image border is not occlusion); visible / full is its visible share.
    """
    from services.sim.render import camera_for_world

    pair, calib = scene.pair, scene.calibration
    cam = camera_for_world(scene.world)
    down_cam = np.array([0.0, 0.0, -1.0]) @ cam.rotation.astype(np.float64)  # world down, camera frame
    leaves: dict[int, LeafTruth] = {}
    for spec in scene.world.leaves:
        leaves[spec.instance_id] = LeafTruth(spec.instance_id, spec.shape, spec.compound_parent is not None, 0,
                                             _projected_px(spec, cam, calib))
    return GroundTruth(pair.labels, pair.depth_m, pair.stem_mask, pair.normals, pair.edge_mm, pair.midrib_mm,
                       pair.points_cam_m, calib.fx, down_cam, leaves)


@dataclass
class Oracle:
    """What the judge finds possible in one scene: every leaf's expert point and the best leaf."""

    experts: dict[int, ExpertPoint]
    best_leaf: int | None  # the graspable leaf with the widest expert point (most visible if none)

    @property
    def graspable(self) -> bool:
        return any(e.passes for e in self.experts.values())


_PHYSICS_EXPERT_CHECKS = 40  # per leaf: the physics is ~1 ms a check; the image prefilter orders them


def scene_oracle(truth: GroundTruth, thresholds: JudgeThresholds | None = None,
                 rules: MetricRules | None = None, *, physics: PhysicsTruth | None = None) -> Oracle:
    """Every visible leaf's expert point and the best leaf, under the image judge or (with
    `physics`) under the physics, whose expert search is prefiltered by the image maps with the
    physics' thresholds and then decided by the physics, fingers across the midrib."""
    experts = {}
    if physics is not None:
        thresholds = _image_prefilter(physics.end_effector)
    for leaf_id in sorted(truth.leaves):
        if truth.leaves[leaf_id].visible_px:
            if physics is not None:
                e = expert_point(truth, leaf_id, thresholds, rules, accept=physics.expert_accept(truth, leaf_id),
                                 max_checks=_PHYSICS_EXPERT_CHECKS)
            else:
                e = expert_point(truth, leaf_id, thresholds, rules)
            if e is not None:
                experts[leaf_id] = e
    passing = [e for e in experts.values() if e.passes]
    if passing:
        best = max(passing, key=lambda e: (e.edge_mm, truth.leaves[e.leaf_id].visible_px)).leaf_id
    elif experts:
        best = max(experts, key=lambda i: truth.leaves[i].visible_px)
    else:
        best = None
    return Oracle(experts, best)


def judge_record(truth: GroundTruth, oracle: Oracle, *, scene: str, difficulty: str, status: str,
                 pixel: tuple[float, float] | None, point_m: Sequence[float] | None,
                 total_ms: float | None = None, grasp_ms: float | None = None, decided_by: str | None = None,
                 thresholds: JudgeThresholds | None = None, rules: MetricRules | None = None,
                 leaf_axis_rad: float = 0.0, physics: PhysicsTruth | None = None) -> GraspRecord:
    """Judge one method's plan on one scene and measure it against the expert (GT only): by the
    physics when `physics` is given (pass the oracle built with it), else by the image judge."""
    rl = rules or MetricRules()
    common = dict(scene=scene, difficulty=difficulty, status=status, graspable_scene=oracle.graspable,
                  total_ms=total_ms, grasp_ms=grasp_ms, decided_by=decided_by)
    if status != "ok" or pixel is None or point_m is None:
        leaf = oracle.best_leaf
        kinds = edge_case_kinds(truth.leaves[leaf], rl) if leaf is not None else []
        compound = leaf is not None and truth.leaves[leaf].compound
        return GraspRecord(success=False, reason="error" if status == "error" else "no_target", leaf_id=leaf,
                           edge_case=kinds, compound_leaf=compound, **common)  # type: ignore[arg-type]
    if physics is not None:
        verdict = judge_physics(physics, point_m, leaf_axis_rad)
    else:
        verdict = judge_grasp(truth, pixel, point_m, thresholds)
    h, w = truth.labels.shape
    u = min(max(int(round(pixel[0])), 0), w - 1)
    v = min(max(int(round(pixel[1])), 0), h - 1)
    leaf = verdict.leaf_id if physics is not None and verdict.leaf_id is not None else truth.nearest_leaf(u, v)
    expert = oracle.experts.get(leaf) if leaf is not None else None
    dist = float(np.linalg.norm(np.asarray(point_m, np.float64) - np.asarray(expert.point_m)) * 1000.0) \
        if expert is not None and np.all(np.isfinite(point_m)) else None
    on_leaf = verdict.leaf_id is not None
    aligned = on_leaf and float(truth.midrib_mm[v, u]) <= rl.fas_midrib_mm and float(truth.edge_mm[v, u]) >= rl.fas_edge_mm
    info = truth.leaves.get(leaf) if leaf is not None else None
    return GraspRecord(
        success=verdict.success, reason=verdict.reason, pixel=(float(pixel[0]), float(pixel[1])),
        point_m=(float(point_m[0]), float(point_m[1]), float(point_m[2])), leaf_id=leaf,
        expert_distance_mm=dist, feature_aligned=bool(aligned),
        edge_case=edge_case_kinds(info, rl) if info else [], compound_leaf=bool(info and info.compound),
        verdict=verdict, **common,  # type: ignore[arg-type]
    )


class GraspRecord(BaseModel):
    """One method on one scene, judged: what the metrics aggregate."""

    scene: str
    difficulty: str
    status: str  # ok | no_target | error
    success: bool
    reason: str | None = None  # a FAILURE_REASON, or "no_target" / "error"
    pixel: tuple[float, float] | None = None
    point_m: tuple[float, float, float] | None = None
    leaf_id: int | None = None  # the chosen GT leaf (at the pixel, else nearest); the oracle's best on no grasp
    graspable_scene: bool = True  # the judge accepts at least one point of some leaf
    expert_distance_mm: float | None = None
    feature_aligned: bool | None = None  # FAS, only for issued grasps
    edge_case: list[str] = Field(default_factory=list)
    compound_leaf: bool = False
    total_ms: float | None = None
    grasp_ms: float | None = None
    decided_by: str | None = None
    verdict: Verdict | None = None  # the judge's measurements, for issued grasps

    @property
    def correct_refusal(self) -> bool:
        return self.status != "ok" and not self.graspable_scene


class MethodMetrics(BaseModel):
    """GPA mm, FAS %, ECH %, PT ms, OSR % (with a 95 % bootstrap interval) for one method."""

    scenes: int
    osr_n: int  # scenes counted for OSR (all but correct refusals)
    osr: float | None
    osr_ci: tuple[float, float] | None
    correct_refusals: int
    ungraspable_scenes: int
    gpa_mm: float | None
    gpa_n: int
    fas: float | None
    fas_n: int
    ech: float | None
    ech_n: int
    pt_ms: float | None  # median timing_ms.total
    grasp_ms: float | None  # median timing_ms.grasp
    failures: dict[str, int]


def bootstrap_ci(successes: Sequence[bool], *, resamples: int = 2000, seed: int = 0,
                 level: float = 0.95) -> tuple[float, float] | None:
    """Percentile bootstrap interval of a success rate (in %), resampling scenes with replacement."""
    x = np.asarray(successes, np.float64)
    if x.size == 0:
        return None
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (resamples, x.size))].mean(axis=1)
    lo, hi = np.percentile(means, [50 * (1 - level), 50 * (1 + level)])
    return float(lo * 100), float(hi * 100)


def _pct(values: Sequence[bool]) -> float | None:
    return float(np.mean(values) * 100) if len(values) else None


def _median(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def aggregate(records: Sequence[GraspRecord], *, resamples: int = 2000) -> MethodMetrics:
    """The paper's metrics over one method's records.

    OSR: share of scenes with a successful grasp; a refusal (no_target/error) counts as a failure
    unless the judge finds no graspable point in the scene (a correct refusal, left out and
    counted apart). GPA: mean 3D distance of issued grasps to the expert point. FAS: share of
    issued grasps within `fas_midrib_mm` of the midrib and `fas_edge_mm` from the edge. ECH: OSR
    over the records whose leaf is an edge case. PT: median total time, pair → grasp.
    """
    counted = [r for r in records if not r.correct_refusal]
    issued = [r for r in records if r.status == "ok"]
    gpa = [r.expert_distance_mm for r in issued if r.expert_distance_mm is not None]
    fas = [bool(r.feature_aligned) for r in issued]
    ech = [r.success for r in counted if r.edge_case]
    failures = Counter(r.reason or "" for r in counted if not r.success)
    return MethodMetrics(
        scenes=len(records),
        osr_n=len(counted),
        osr=_pct([r.success for r in counted]),
        osr_ci=bootstrap_ci([r.success for r in counted], resamples=resamples),
        correct_refusals=sum(r.correct_refusal for r in records),
        ungraspable_scenes=sum(not r.graspable_scene for r in records),
        gpa_mm=float(np.mean(gpa)) if gpa else None,
        gpa_n=len(gpa),
        fas=_pct(fas),
        fas_n=len(fas),
        ech=_pct(ech),
        ech_n=len(ech),
        pt_ms=_median([r.total_ms for r in records]),
        grasp_ms=_median([r.grasp_ms for r in records]),
        failures={k: failures[k] for k in (*FAILURE_REASONS, "no_target", "error") if failures[k]},
    )


def paired_comparison(a: Sequence[GraspRecord], b: Sequence[GraspRecord]) -> dict[str, float | int]:
    """Scene-by-scene A vs B on success: wins, losses, ties, and the exact McNemar (sign) p-value."""
    by_scene = {r.scene: r for r in b}
    wins = losses = both = neither = 0
    for ra in a:
        rb = by_scene.get(ra.scene)
        if rb is None or (ra.correct_refusal and rb.correct_refusal):
            continue
        if ra.success and rb.success:
            both += 1
        elif ra.success:
            wins += 1
        elif rb.success:
            losses += 1
        else:
            neither += 1
    n = wins + losses
    k = min(wins, losses)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
    return {"wins": wins, "losses": losses, "both_succeed": both, "both_fail": neither, "mcnemar_p": p}


def criteria_markdown(thresholds: JudgeThresholds | None = None, rules: MetricRules | None = None) -> str:
    """The judge thresholds and metric rules with their justification, as markdown (one source: the models)."""
    th, rl = thresholds or JudgeThresholds(), rules or MetricRules()
    doc = inspect.cleandoc(JudgeThresholds.__doc__ or "").split("\n", 1)[1].strip()
    lines = [doc.replace("\n  * ", "\n- ").replace("\n    ", " ").replace(":\n- ", ":\n\n- ", 1), "",
             "Judge thresholds (a grasp succeeds only if all hold, checked in this order):", ""]
    for name, info in JudgeThresholds.model_fields.items():
        lines.append(f"- `{name}` = {getattr(th, name):g}: {info.description}")
    lines += ["", "Metric rules:", ""]
    for name, info in MetricRules.model_fields.items():
        value = getattr(rl, name)
        shown = ", ".join(value) if isinstance(value, tuple) else f"{value:g}"
        lines.append(f"- `{name}` = {shown}: {info.description}")
    return "\n".join(lines)
