"""Every constant of the grasp planner, with the paper's values as defaults (DESIGN.md errata applied)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from services.grasp.exploration import ExplorationConfig
from shared.errors import BadInput

__all__ = ["LeafWeights", "GraspWeights", "GraspConfig", "ABLATIONS", "updated_config"]

# Names accepted by `--without` / GraspConfig.without.
ABLATIONS = ("clutter", "distance", "visibility", "flatness", "approach", "edge", "accessibility", "stem",
             "confidence_weighting")


class LeafWeights(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clutter: float = Field(0.35, ge=0)
    distance: float = Field(0.35, ge=0)
    visibility: float = Field(0.30, ge=0)


class GraspWeights(BaseModel):
    model_config = ConfigDict(extra="forbid")
    flatness: float = Field(0.25, ge=0)
    approach: float = Field(0.40, ge=0)
    edge: float = Field(0.20, ge=0)
    accessibility: float = Field(0.15, ge=0)


class GraspConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: Literal["hybrid", "geometric", "neural", "static"] = "hybrid"
    leaf_weights: LeafWeights = Field(default_factory=LeafWeights)
    grasp_weights: GraspWeights = Field(default_factory=GraspWeights)
    distance_scale_m: float = Field(0.3, gt=0, description="S_distance = exp(-d_mean / scale)")
    flatness_alpha: float = Field(5.0, gt=0, description=(
        "F = exp(-alpha·|grad D|), D the metric depth map in metres, gradient per image pixel"))
    surface_fit_sigma_mm: float = Field(3.0, gt=0, description=(
        "slopes and normals come from a plane fitted to the leaf's depth around each pixel, "
        "Gaussian-weighted with this sigma (mm on the leaf)"))
    approach_ray_share: float = Field(0.3, ge=0, le=1, description="share of the camera-ray term in A(p); "
                                      "the rest is the leaf normal against the approach direction")
    # The paper's d_safe is 5 mm. Ours is the radius of the open fingers' footprint (half the 30 mm
    # jaw opening the grasp judge assumes): only then does the whole footprint land on lamina. On
    # validation scenes (seeds 40000–40039, never the benchmark) 5 mm left OSR at 0.875, 15 mm 0.95.
    edge_safe_mm: float = Field(15.0, gt=0, description="E = min(1, d_edge / d_safe)")
    # With E flat beyond d_safe the other terms place the point anywhere on a wide plateau;
    # saturating at the leaf's own inscribed radius makes the deepest point — on the midrib where
    # the lamina is widest — E's peak. Validation seeds 40000–40059 / 40060–40119 (geometric mode):
    # GPA 5.1 / 3.5 mm against 13.4 / 12.2 with d_safe, OSR unchanged (98.3 / 100 %).
    edge_saturation: Literal["d_safe", "inscribed_radius"] = Field("inscribed_radius", description=(
        "where E reaches 1: at d_safe (the paper), or at the leaf's inscribed radius when that is larger"))
    # The paper gives alpha = 0.1 without a unit; per pixel of its 1440x1080 camera at 0.35 m that is
    # ≈ 0.37 per mm. 0.3 per mm (95 % of full score 10 mm from a stem, the judge's one finger width)
    # beat 0.1 on the same validation seeds: OSR 98.3 / 100 % vs 96.7 / 98.3 %, GPA 5.1 / 3.5 vs 7.1 / 7.2 mm.
    stem_alpha_per_mm: float = Field(0.3, ge=0, description="stem penalty exp(-alpha·d_stem_mm)")
    accessibility_centre_share: float = Field(0.7, ge=0, le=1)
    min_leaf_area_cm2: float = Field(4.0, ge=0, description="smaller leaves cannot be gripped")
    min_inscribed_radius_mm: float = Field(6.0, ge=0, description=(
        "a leaf whose deepest point is nearer its margin than this has no point where the 6×6 mm needle "
        "array (half-diagonal 4.2 mm) plus ≈ 2 mm positioning error lands on lamina: a petiole or stem "
        "segmented as a leaf, a grass blade"))
    # The judge takes a point up to 22° steep; a leaf whose best-fit plane is steeper than 30° rarely
    # has such a patch (small, curled leaflets in a crowded canopy). Validation seeds 45000–45039
    # (dense canopies): OSR 90 → 100 %, GPA 8.8 → 5.9 mm; 25° lost a usable leaf on seeds 40060+.
    max_leaf_tilt_deg: float = Field(30.0, gt=0, le=90, description=(
        "leaves whose fitted plane is steeper than this against the approach direction are skipped"))
    max_leaf_occlusion: float = Field(0.6, ge=0, le=1, description="leaves with less known depth are skipped")
    leaves_to_try: int = Field(3, ge=1, description="leaves whose candidates validation may fall back to")
    candidates: int = Field(20, ge=1)
    candidate_separation_px: float = Field(10.0, ge=0)
    patch_footprint_m: float = Field(0.04, gt=0, description="side of the square a 32x32 patch covers")
    cnn_cap: float = Field(0.3, ge=0, le=1, description="w_ML = min(cap, 0.6·C)")
    cnn_confidence_gain: float = Field(0.6, ge=0)
    fallback_confidence: float = Field(0.4, ge=0, le=1, description="all C below this → geometric decides")
    static_cnn_weight: float = Field(0.3, ge=0, le=1, description="static mode: S = (1-w)·S_CV + w·S_ML")
    # Which validated candidate a plan executes beyond the greedy one, and how often (issue 11).
    exploration: ExplorationConfig = ExplorationConfig()
    # Chosen on validation plants only (`python -m bench.leaf_veto_validation --n 100`, seeds 24000–24999,
    # shipped model graspcnn-fleet-r4-8b699b, judged by the grasp physics, 100 plants a level, paired).
    # Veto off → 0.5: compound 61 → 62 % (2 wins : 1 loss), crowded 86 → 87 % (1 : 0), mixed 96 → 96 %
    # (no leaf vetoed), tilted-without-pose 86 → 88 % (2 : 0); all 400: 82.2 → 83.2 % (5 : 1, p = 0.22),
    # against geometric 81.5 % (11 : 4, p = 0.12). The only threshold of 0.3–0.7 no worse than off on
    # every level and better on compound and crowded, by few plants: 0.45 and 0.6 lost to the veto off
    # on compound (0 : 2, 1 : 4), so the gain is small and not yet significant (BENCHMARKS.md, issue 11).
    # Off since the merged-leaflet ordering (min_leaf_solidity): the leaf a veto passes to is now more
    # often a worse one. On the validation twins (compound and tilted-without-pose 150 each, mixed and
    # crowded 60; `python -m bench.validation --model services/grasp/default_model`) the veto at 0.5
    # against off: compound 115 vs 121 of 150 (2 : 8), tilted 147 vs 145 (2 : 0), mixed and crowded
    # equal; against geometric the veto lost on compound 2 : 10 (exact p = 0.039), off 0 : 2.
    cnn_leaf_veto: float = Field(0.0, ge=0, le=1, description=(
        "hybrid: a leaf whose best validated candidate has S_ML below this is passed over for the next "
        "ranked leaf (kept as the fallback); 0 turns the veto off"))
    gripper_clearance_radius_m: float = Field(0.015, gt=0, description="corridor radius above the point")
    corridor_margin_m: float = Field(0.005, ge=0, description="something this much above the point blocks it")
    corridor_max_blocked_mm2: float = Field(14.0, ge=0, description=(
        "more surface than this (mm², at its own depth) above the point inside the corridor blocks it"))
    # The corridor is checked in 3D along the gantry's vertical (services.grasp.corridor): up to
    # where an overhanging neighbour still meets the descending tool, and the target leaf's own
    # lamina only above the slot's top (its tilt inside the slot is the tilt rule's business).
    corridor_height_m: float = Field(0.15, gt=0, description="how far above the point the corridor is checked")
    # The fingers' own paths (services.grasp.corridor.check_fingers), chosen on the validation twins
    # (`python -m bench.validation --n 40 --sets compound,crowded`, 30 for mixed and tilted-without-pose):
    # no finger check 65.0 / 95.0 % (compound / crowded); other leaves 2 mm above the point 60.0 / 97.5;
    # 5 mm 65.0 / 97.5; stems under a finger from 5 mm below the point (the rachis beside a leaflet:
    # most of the compound twin's blocked grasps) with leaves at 5 mm 67.5 / 97.5 (blocked 7 → 5);
    # mixed and tilted-without-pose 93.3 / 93.3 with every variant. The target's own surface under a
    # finger (4–8 mm) lost on both.
    finger_check: bool = Field(True, description=(
        "check the two fingers' paths down beside the point (closing across the midrib) for other "
        "leaves higher than the point"))
    finger_thickness_m: float = Field(0.004, gt=0, description="each finger along the closing axis, outside the pads")
    finger_pad_width_m: float = Field(0.010, gt=0, description="the fingers' width across the closing axis")
    finger_error_mm: float = Field(2.0, ge=0, description=(
        "positioning error (gantry repeatability, hand-eye calibration, stereo): each finger's box grows by it"))
    finger_margin_m: float = Field(0.005, ge=0, description=(
        "another surface under a finger this much above the point is met before the lamina is in the slot"))
    finger_max_blocked_mm2: float = Field(9.0, ge=0, description=(
        "more surface than this under the fingers blocks (the physics brushes a 3 × 3 mm patch aside)"))
    finger_own_margin_m: float | None = Field(None, ge=0, description=(
        "the target leaf's own surface under a finger this much above the point blocks too (a "
        "neighbouring leaflet merged into the target); None: not counted"))
    finger_stems: bool = Field(True, description=(
        "a detected stem or petiole under a finger from finger_stem_below_mm below the point up blocks: the "
        "rachis beside a compound leaf's leaflet"))
    finger_stem_below_mm: float = Field(5.0, ge=0, description=(
        "how far under the point a stem under a finger still meets it (the tips go 6 mm below, 1 mm of lip)"))
    corridor_own_margin_m: float = Field(0.012, ge=0, description=(
        "the target leaf's own surface this much above the point (the 12 mm slot's top) blocks"))
    corridor_slot_below_m: float = Field(0.0, ge=0, description=(
        "other leaves' surface from this far below the point up count too: they would lie in the slot "
        "with the target (two leaves taken); 0 counts only surface above corridor_margin_m"))
    stem_clearance_mm: float = Field(12.0, ge=0, description=(
        "a detected stem or petiole this close to the vertical through the point (in the corridor's height "
        "band) rejects it: a finger width plus positioning error"))
    stem_below_point_mm: float = Field(12.0, ge=0, description=(
        "how far under the point a stem still meets the descending fingers (their tips go 6 mm below)"))
    min_point_edge_mm: float = Field(8.0, ge=0, description=(
        "perceived distance from the point to its leaf's outline: needle array half-diagonal 4.2 mm + "
        "positioning error 2 mm + tissue the pads need ≈ 2 mm"))
    # Chosen on the validation twins (bench.validation, 20 scenes a set): 18° (the physics takes 21.8°
    # at the point, minus the plane fit's error) and an area reference of 200 mm² took crowded from
    # 85 to 100 % with mixed, compound and tilted-without-pose unchanged (100 / 80 / 95 %).
    max_point_tilt_deg: float = Field(18.0, gt=0, le=90, description=(
        "candidates whose local lamina (the plane fit at the point) is steeper than this against the "
        "vertical are rejected: over the 30 mm jaw opening a surface tilted θ rises 15·tanθ each side, "
        "which must stay in half the 12 mm slot: θ ≤ 21.8°"))
    # The point's 3 mm plane fit missed laminae that tilt more across the 30 mm opening (curled or
    # twisted leaflets): on the validation twins every such "tilt" failure but one (compound 150,
    # mixed / crowded 60, tilted-without-pose 150) had a point tilt under 18°. At 18° (the point
    # rule's value) compound 82.0 → 82.7, mixed 96.7 → 98.3, crowded 93.3 → 95.0, tilted 98.7 = 98.7
    # (3 : 0 paired); 16° lost a tilted plant to no target, 20 / 21° kept the compound failure.
    max_slot_tilt_deg: float = Field(18.0, gt=0, le=90, description=(
        "candidates whose lamina across the slot (a plane and a bend fitted over the jaw opening × the "
        "pad width, along the closing axis: what the pads meet) is steeper than this are rejected; 90: off"))
    min_graspable_area_mm2: float = Field(0.0, ge=0, description=(
        "leaves with less lamina than this at least min_point_edge_mm inside their outline are skipped"))
    graspable_area_ref_mm2: float = Field(200.0, ge=0, description=(
        "leaf ranking: the weighted score times A/(A + ref), A the leaf's graspable area (0: off)"))
    # Chosen on the validation twins (`python -m bench.validation --n 150 --sets compound`, 60 for
    # mixed,crowded and tilted-without-pose; geometric mode), against off: 0.88 / 0.90 / 0.92 / 0.94 / 0.95
    # compound 72.7 → 76.7 / 79.3 / 82.0 / 79.3 / 72.0 %; at 0.92 mixed 95.0 → 96.7, crowded 96.7 → 93.3
    # (two merged instances passed over, four next-ranked leaves that fail on tilt, a stem, a merged
    # neighbour), tilted-without-pose 96.7 = 96.7. Closing 1 / 4 mm instead of 2 lost on compound.
    min_leaf_solidity: float = Field(0.92, ge=0, le=1, description=(
        "leaves whose outline (teeth closed over) fills less of its convex hull than this are tried after "
        "every other eligible leaf: likely several leaflets of a compound leaf merged into one instance "
        "(leaf_selection.leaf_solidity); 0: off"))
    solidity_close_mm: float = Field(2.0, ge=0, description="closing radius over the serration before the solidity is measured")
    grasp_on_filled_depth: bool = Field(False, description=(
        "let a candidate lie on a pixel whose depth perception filled from the leaf's fitted surface "
        "(LeafScene.depth_filled) rather than measured; off: only measured (or never-filled) pixels"))
    estimate_vertical: bool = Field(True, description=(
        "without a camera pose, estimate the vertical from the ground plane (else the camera axis)"))
    no_pose_margin_mm: float = Field(5.0, ge=0, description=(
        "added to the corridor radius, stem clearance and edge margin when the vertical is only the "
        "camera axis (no pose, no ground plane): a 5–8° tilt moves the descent 5–10 mm over its height"))
    workspace_depth_m: tuple[float, float] = Field((0.2, 0.8), description="reachable camera depth range")
    workspace_half_width_m: float = Field(0.25, gt=0, description="reachable |X|, |Y| in the camera frame")
    kalman_process_noise_m: float = Field(0.003, gt=0)
    kalman_measurement_noise_m: float = Field(0.004, gt=0)
    without: frozenset[str] = Field(default_factory=frozenset, description="ablation switches, see ABLATIONS")

    @model_validator(mode="after")
    def _known_ablations(self) -> GraspConfig:
        unknown = set(self.without) - set(ABLATIONS)
        if unknown:
            raise ValueError(f"unknown ablation(s) {sorted(unknown)}; known: {', '.join(ABLATIONS)}")
        lo, hi = self.workspace_depth_m
        if not 0 < lo < hi:
            raise ValueError("workspace_depth_m must be (near, far) with 0 < near < far")
        return self

    def uses(self, term: str) -> bool:
        return term not in self.without


def updated_config(config: GraspConfig, changes: dict[str, Any]) -> GraspConfig:
    """`config` with a partial update applied (nested weights merge field by field), validated as
    a whole; BadInput (code ``invalid_config``) naming the first field at fault."""
    try:
        new = GraspConfig.model_validate(_merge(config.model_dump(), changes))
    except ValidationError as exc:
        raise BadInput(f"invalid config: {_first_error(exc)}", code="invalid_config") from exc
    if sum(new.leaf_weights.model_dump().values()) <= 0:
        raise BadInput("invalid config: leaf_weights must not all be zero", code="invalid_config")
    if sum(new.grasp_weights.model_dump().values()) <= 0:
        raise BadInput("invalid config: grasp_weights must not all be zero", code="invalid_config")
    return new


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _first_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "config"
    return f"{where}: {first['msg']}"
