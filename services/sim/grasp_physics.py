"""The one physical truth of a grasp: what the open fingers and the needle guide meet on their way
down the gantry's true vertical, and what they close on.

Used by the simulated greenhouse (the XM430 emulator's close, `services.sim.outcome`) and by the
benchmark's judge (`bench.judge`, mode "physics"): one truth for the world and the yardstick.

The tool descends along world −Z (z up, metres) from the approach height to its grasp pose: the
fingertip centre at `tip_m`, the fingers closing along the horizontal `closing_dir`. Its swept
volume, in a descent frame (x along the closing axis, y across it, h up from the final tips):

    slot     |x| ≤ opening/2,                    |y| ≤ pad_width/2,  −tip_tolerance ≤ h ≤ slot_depth
    guide    the slot's footprint above the slot: h > slot_depth (the needle guide and its housing)
    fingers  opening/2 < |x| ≤ opening/2 + finger_thickness, |y| ≤ pad_width/2, h > −tip_tolerance

each up to `approach_height + body_height` (what passes through the pre-grasp pose too). It meets
every surface of the world: leaves of every plant in reach (neighbours and hidden leaves too),
stems, petioles and rachises (tubes with their radius), pot rims, the bench floor and every
`PlantWorld.solids` box. Leaves are compliant sheets (a finger that meets one after the target
lamina is in the slot pushes it down and out of the way); everything else is rigid.

Rules, in this order (`GraspCheck.rule`, each with a sentence in `GraspCheck.reason`):

- ``blocked``: something is hit above the slot before the target lamina is in it: another leaf
  under a finger higher than the target, anything between the fingers above the slot (the needle
  guide lands on it), a stem under a finger, a rigid solid (tray rim, bench, pot rim) anywhere in
  the swept volume. Physically: the fingers close on air — a rigid obstacle stops the descent
  above the lamina; a leaf in the way is pushed down onto the target and shoves it out of the
  slot as the pads close. The gripper reads EMPTY (the learning loop gets a failure label);
- ``double``: a second leaf inside the slot with the target when the fingers close: the pads
  stall at two leaf thicknesses, the gripper reads HELD and the needle samples two leaves;
- ``miss``: no lamina between the fingers at all (the fingers close on air);
- ``edge``: the pinch closer than `EndEffector.edge_margin_mm` to the target leaf's TRUE outline;
- ``stem``: a stem or petiole in the slot, or closer than `stem_clearance_mm` to the pinch (the
  pads stall on it, at its diameter: wider than a leaf);
- ``tilt``: the lamina across the slot steeper than `max_tilt_deg`;
- ``curl``: the lamina bends across the slot more than `max_curl_mm`;
- ``depth``: the target lamina is not inside the slot's height at the pinch;
- else ``held``: the pads stall on one leaf, and the needle takes a sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.sim.plant import PlantWorld, SolidBox, sample_leaf, sample_tube

__all__ = [
    "Rule",
    "RULES",
    "FAILURE_RULES",
    "PhysicalOutcome",
    "EndEffector",
    "Pot",
    "Surfaces",
    "WorldPart",
    "GraspCheck",
    "POT_RIM_WIDTH_M",
    "surfaces_of_world",
    "check_grasp",
    "tool_axes",
    "physical_outcome",
]

Rule = Literal["held", "blocked", "double", "miss", "edge", "stem", "tilt", "curl", "depth"]
RULES: tuple[str, ...] = ("held", "blocked", "double", "miss", "edge", "stem", "tilt", "curl", "depth")
FAILURE_RULES: tuple[str, ...] = RULES[1:]
# What the gripper physically gets (GraspAttempt.outcome): a leaf, air, a stem, or two leaves.
PhysicalOutcome = Literal["held", "empty", "stem", "blocked", "double"]

# The renderer draws a pot's rim as an 8 mm ring level with the soil (services/sim/render.py).
POT_RIM_WIDTH_M = 0.008


@dataclass(frozen=True)
class EndEffector:
    """The paper's end effector (§4.1.1), and every grasp threshold derived from it, in one place.

    Two lateral fingers closed by an XM430 (current-based position mode), a vertical stepper that
    lowers a microneedle array between them, an 80 mm stereo pair above. The paper prints no finger
    dimensions, so these are the assumed ones: jaw opening 30 mm, pads 10 mm wide, fingers 4 mm
    thick, a 12 mm slot between the fingertips and the needle guide, a 6 × 6 mm needle array,
    gantry + calibration positioning error ≈ 2 mm. The planner's descent corridor (15 mm radius)
    is the same jaw opening seen whatever the yaw.
    """

    jaw_opening_m: float = 0.030  # between the pads, fingers open
    pad_width_m: float = 0.010  # along the tool's Y (across the closing axis)
    finger_thickness_m: float = 0.004  # each finger, along the closing axis, outside the pads
    slot_depth_m: float = 0.012  # fingertips → needle guide: where the lamina must lie at the close
    tip_tolerance_m: float = 0.001  # tissue this far below the tips is still caught by the pad lips
    body_height_m: float = 0.050  # fingers and needle-guide housing above the tips (swept too)
    approach_height_m: float = 0.08  # pre-grasp above the grasp point (motion's approach_height_m)
    grasp_depth_m: float = 0.006  # tips below the planned surface point: the lamina mid-slot
    needle_array_mm: float = 6.0  # side of the square microneedle array
    positioning_error_mm: float = 2.0  # gantry repeatability + hand-eye calibration + stereo
    pinch_tissue_mm: float = 2.0  # lamina the pads need around the array to hold it flat
    min_leaf_contact_mm2: float = 9.0  # a leaf patch smaller than 3 × 3 mm is brushed aside
    leaf_thickness_m: float = 0.0004
    pads_m: float = 0.001  # both silicone pads together, fully compressed
    open_ticks: int = 2900
    closed_ticks: int = 1100

    @property
    def edge_margin_mm(self) -> float:
        """Needle array half-diagonal (6 × 6 mm → 4.24 mm) + positioning error (2 mm) + tissue the
        pads need (2 mm) ≈ 8.2 mm: every needle pierces lamina held by the pads even when the
        gantry lands 2 mm off. Closer, the paper's tearing and slipping failures at the margin."""
        return self.needle_array_mm / math.sqrt(2.0) + self.positioning_error_mm + self.pinch_tissue_mm

    @property
    def stem_clearance_mm(self) -> float:
        """Pad width (10 mm) + positioning error (2 mm) = 12 mm from the pinch to a stem's surface:
        nearer, a pad lands on or against the stem whichever way it closes across the leaf; the
        servo stalls on the stem and the needle may hit it."""
        return self.pad_width_m * 1000.0 + self.positioning_error_mm

    @property
    def max_tilt_deg(self) -> float:
        """A lamina centred in the slot may rise or fall half the slot depth (6 mm) over half the jaw
        opening (15 mm): atan(6/15) ≈ 21.8°. Steeper, one pad meets it outside the slot and pushes
        it away instead of taking it in."""
        return math.degrees(math.atan2(self.slot_depth_m / 2, self.jaw_opening_m / 2))

    @property
    def max_curl_mm(self) -> float:
        """The same half slot depth (6 mm) for the bend: the sagitta of the lamina over half the jaw
        opening (quadratic fit along the closing axis). More, the pads meet the cupped sides first
        and fold the lamina instead of clamping it flat under the needles."""
        return self.slot_depth_m / 2 * 1000.0

    @property
    def depth_tolerance_mm(self) -> float:
        """How far a planned point's depth may be off: the lamina stays in the slot from the tips
        (grasp depth below it) to the guide (slot depth − grasp depth above it); the smaller side."""
        return min(self.grasp_depth_m + self.tip_tolerance_m, self.slot_depth_m - self.grasp_depth_m) * 1000.0

    @property
    def reach_m(self) -> float:
        """Horizontal radius of the swept footprint (a finger's outer corner)."""
        return math.hypot(self.jaw_opening_m / 2 + self.finger_thickness_m, self.pad_width_m / 2)

    @property
    def sweep_top_m(self) -> float:
        return self.approach_height_m + self.body_height_m

    def ticks_for_gap(self, gap_m: float) -> float:
        """Servo position at which the pads are `gap_m` apart (linear linkage)."""
        frac = min(1.0, max(0.0, gap_m / self.jaw_opening_m))
        return self.closed_ticks + frac * (self.open_ticks - self.closed_ticks)

    @property
    def closing_sign(self) -> int:
        return 1 if self.closed_ticks > self.open_ticks else -1

    def thresholds(self) -> dict[str, tuple[float, str]]:
        """Every derived threshold with its reasoning (for BENCHMARKS and the bench report)."""
        out: dict[str, tuple[float, str]] = {}
        for name in ("edge_margin_mm", "stem_clearance_mm", "max_tilt_deg", "max_curl_mm", "depth_tolerance_mm"):
            doc = getattr(type(self), name).__doc__ or ""
            out[name] = (round(float(getattr(self, name)), 2), " ".join(doc.split()))
        return out


@dataclass(frozen=True)
class Pot:
    """A pot seen from above: its rim is a rigid ring around the soil (soft, ignored)."""

    centre_m: tuple[float, float]
    radius_m: float
    top_z_m: float
    rim_width_m: float = POT_RIM_WIDTH_M


class _XYGrid:
    """Points binned in square XY cells, for the few cells under the tool."""

    def __init__(self, xyz: np.ndarray, cell_m: float) -> None:
        self.cell_m = cell_m
        if len(xyz) == 0:
            self.keys = np.zeros(0, np.int64)
            self.order = np.zeros(0, np.int64)
            return
        ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
        keys = (ij[:, 0] << 32) + ij[:, 1]
        self.order = np.argsort(keys, kind="stable")
        self.keys = keys[self.order]

    def query(self, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        """Indices of the points in the cells that overlap [x0, x1] × [y0, y1]."""
        if len(self.keys) == 0:
            return np.zeros(0, np.int64)
        i0, i1 = math.floor(x0 / self.cell_m), math.floor(x1 / self.cell_m)
        j0, j1 = math.floor(y0 / self.cell_m), math.floor(y1 / self.cell_m)
        parts = []
        for i in range(i0, i1 + 1):
            lo = np.searchsorted(self.keys, (i << 32) + j0, "left")
            hi = np.searchsorted(self.keys, (i << 32) + j1, "right")
            if hi > lo:
                parts.append(self.order[lo:hi])
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


@dataclass
class Surfaces:
    """Every surface of one plant's world that the tool can meet, in that world's frame (z up, m).

    Leaves and tubes are dense surface samples; pots, the floor and solid boxes are analytic.
    """

    spacing_m: float
    leaf_xyz: np.ndarray  # (N, 3) float32
    leaf_id: np.ndarray  # (N,) int32
    leaf_edge_mm: np.ndarray  # (N,) float32: distance to that leaf's true outline, hidden parts included
    tube_xyz: np.ndarray  # (M, 3) float32: tube surface points
    tube_radius_m: np.ndarray  # (M,) float32
    pots: tuple[Pot, ...] = ()
    solids: tuple[SolidBox, ...] = ()
    floor_z_m: float | None = None  # the bench the pots stand on (rigid)
    _grids: dict[str, _XYGrid] = field(default_factory=dict, repr=False)

    def grid(self, which: Literal["leaf", "tube"]) -> _XYGrid:
        if which not in self._grids:
            xyz = self.leaf_xyz if which == "leaf" else self.tube_xyz
            self._grids[which] = _XYGrid(xyz, 0.02)
        return self._grids[which]

    def bounds_xy(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of every sampled surface (what is worth querying)."""
        pts = [p for p in (self.leaf_xyz, self.tube_xyz) if len(p)]
        if not pts:
            return (0.0, 0.0, 0.0, 0.0)
        allp = np.concatenate(pts)
        return (float(allp[:, 0].min()), float(allp[:, 0].max()), float(allp[:, 1].min()), float(allp[:, 1].max()))


def surfaces_of_world(world: PlantWorld, spacing_m: float = 0.001) -> Surfaces:
    """Sample a generated plant's leaves (every one, neighbours' too) and tubes; add its pot, the
    floor under it and its solids. 1 mm spacing: the edge distance at the pinch is interpolated
    between samples (see `check_grasp`), the rules' thresholds are several mm."""
    leaves = [sample_leaf(leaf, spacing_m, colour=False) for leaf in world.leaves]
    tubes = [sample_tube(t, spacing_m, world.seed + i) for i, t in enumerate(world.tubes)]
    radii = [np.full(len(s.xyz), t.radius_m, np.float32) for s, t in zip(tubes, world.tubes, strict=True)]
    empty3 = np.zeros((0, 3), np.float32)
    return Surfaces(
        spacing_m=spacing_m,
        leaf_xyz=np.concatenate([s.xyz for s in leaves]) if leaves else empty3,
        leaf_id=np.concatenate([s.instance for s in leaves]) if leaves else np.zeros(0, np.int32),
        leaf_edge_mm=np.concatenate([s.edge_mm for s in leaves]) if leaves else np.zeros(0, np.float32),
        tube_xyz=np.concatenate([s.xyz for s in tubes]) if tubes else empty3,
        tube_radius_m=np.concatenate(radii) if radii else np.zeros(0, np.float32),
        # The target's pot (soil at z = 0) and every neighbour plant's own pot.
        pots=(Pot((0.0, 0.0), world.pot_radius_m, 0.0),)
        + tuple(Pot((p.centre_m[0], p.centre_m[1]), p.radius_m, p.centre_m[2]) for p in world.pots),
        solids=tuple(world.solids),
        floor_z_m=-world.pot_height_m,
    )


@dataclass(frozen=True)
class WorldPart:
    """One plant's surfaces placed in the judged frame: judged point = local point + offset."""

    surfaces: Surfaces
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    label: str = ""


@dataclass(frozen=True)
class GraspCheck:
    """What the physics decided for one grasp, with the measurements that decided it."""

    rule: Rule
    reason: str
    target_part: str | None = None  # label of the WorldPart whose leaf is the target
    leaf_id: int | None = None  # the target leaf (its world's instance id)
    lamina_height_mm: float | None = None  # target lamina at the pinch, above the final tips
    edge_mm: float | None = None
    stem_mm: float | None = None
    tilt_deg: float | None = None
    curl_mm: float | None = None
    coverage: float = 0.0  # share of the slot footprint over target tissue
    blocked_by: str | None = None
    blocked_area_mm2: float | None = None
    leaves_in_slot: tuple[int, ...] = ()
    gap_m: float | None = None  # where the pads stall (None: they close fully)

    @property
    def success(self) -> bool:
        return self.rule == "held"


def physical_outcome(rule: Rule) -> PhysicalOutcome:
    """What the gripper physically gets for a rule: the fingers stall on a leaf, two leaves or a
    stem; close on air after a block; close fully otherwise (edge: it slips out; tilt and curl:
    pushed away or folded out; depth and miss: nothing between the pads)."""
    if rule in ("held", "stem", "blocked", "double"):
        return rule  # type: ignore[return-value]
    return "empty"


def tool_axes(closing_dir: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal closing axis and the axis across it (unit, world XY) for a closing direction."""
    c = np.array([float(closing_dir[0]), float(closing_dir[1]), 0.0])
    norm = float(np.linalg.norm(c))
    if norm < 1e-9:
        raise ValueError("the closing direction must have a horizontal component")
    c /= norm
    return c, np.array([-c[1], c[0], 0.0])


@dataclass
class _Gathered:
    """Points of every part near the tool, in the descent frame (x, y, h)."""

    leaf_xyh: np.ndarray
    leaf_key: np.ndarray  # (part index << 20) | leaf id
    leaf_edge_mm: np.ndarray
    tube_xyh: np.ndarray
    tube_radius_m: np.ndarray
    spacing_m: float


def _gather(parts: Sequence[WorldPart], tip: np.ndarray, c: np.ndarray, n: np.ndarray, reach: float) -> _Gathered:
    leaf_xyh, leaf_key, leaf_edge, tube_xyh, tube_r = [], [], [], [], []
    spacing = max((p.surfaces.spacing_m for p in parts), default=0.001)
    for k, part in enumerate(parts):
        s, off = part.surfaces, np.asarray(part.offset_m, float)
        local = tip - off
        box = (local[0] - reach, local[0] + reach, local[1] - reach, local[1] + reach)
        for which in ("leaf", "tube"):
            idx = s.grid(which).query(*box)  # type: ignore[arg-type]
            xyz = (s.leaf_xyz if which == "leaf" else s.tube_xyz)[idx].astype(np.float64) - local
            xyh = np.stack([xyz @ c, xyz @ n, xyz[:, 2]], axis=1)
            near = np.hypot(xyh[:, 0], xyh[:, 1]) <= reach
            if which == "leaf":
                leaf_xyh.append(xyh[near])
                leaf_key.append((np.int64(k) << 20) | s.leaf_id[idx][near].astype(np.int64))
                leaf_edge.append(s.leaf_edge_mm[idx][near])
            else:
                tube_xyh.append(xyh[near])
                tube_r.append(s.tube_radius_m[idx][near])

    def cat3(a: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros((0, 3))

    def cat1(a: list[np.ndarray], dt: type) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros(0, dt)

    return _Gathered(cat3(leaf_xyh), cat1(leaf_key, np.int64), cat1(leaf_edge, np.float32), cat3(tube_xyh),
                     cat1(tube_r, np.float32), spacing)


def _rect_overlaps_box(tip: np.ndarray, c: np.ndarray, n: np.ndarray, half_x: float, half_y: float,
                       box_min: Sequence[float], box_max: Sequence[float]) -> bool:
    """Does the tool's footprint rectangle (rotated) overlap an axis-aligned box's XY extent?
    Separating axes: the world X and Y axes and the rectangle's two axes."""
    centre_b = np.array([(box_min[0] + box_max[0]) / 2, (box_min[1] + box_max[1]) / 2])
    half_b = np.array([(box_max[0] - box_min[0]) / 2, (box_max[1] - box_min[1]) / 2])
    d = centre_b - tip[:2]
    u, v = c[:2], n[:2]
    for axis in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), u, v):
        r_rect = half_x * abs(float(u @ axis)) + half_y * abs(float(v @ axis))
        r_box = half_b[0] * abs(float(axis[0])) + half_b[1] * abs(float(axis[1]))
        if abs(float(d @ axis)) > r_rect + r_box:
            return False
    return True


def _rect_meets_ring(tip: np.ndarray, c: np.ndarray, n: np.ndarray, half_x: float, half_y: float,
                     centre: Sequence[float], r_in: float, r_out: float) -> bool:
    """Does the footprint rectangle meet the ring r_in ≤ r ≤ r_out? It is connected, so it does
    when its nearest point is inside r_out and its farthest corner outside r_in."""
    d = np.array([centre[0] - tip[0], centre[1] - tip[1]])
    local = np.array([float(d @ c[:2]), float(d @ n[:2])])
    nearest = np.clip(local, [-half_x, -half_y], [half_x, half_y])
    near = float(np.linalg.norm(local - nearest))
    far = float(np.hypot(abs(local[0]) + half_x, abs(local[1]) + half_y))
    return near <= r_out and far >= r_in


def _rigid_hits(parts: Sequence[WorldPart], tip: np.ndarray, c: np.ndarray, n: np.ndarray,
                ee: EndEffector) -> list[tuple[float, str]]:
    """(height above the final tips, what) of every rigid thing in the swept volume."""
    half_x, half_y = ee.jaw_opening_m / 2 + ee.finger_thickness_m, ee.pad_width_m / 2
    top, tol = ee.sweep_top_m, ee.tip_tolerance_m
    hits: list[tuple[float, str]] = []
    for part in parts:
        s, off = part.surfaces, np.asarray(part.offset_m, float)
        where = f" of {part.label}" if part.label else ""
        for pot in s.pots:
            h = pot.top_z_m + off[2] - tip[2]
            centre = (pot.centre_m[0] + off[0], pot.centre_m[1] + off[1])
            if tol < h <= top + ee.slot_depth_m and _rect_meets_ring(
                    tip, c, n, half_x, half_y, centre, pot.radius_m, pot.radius_m + pot.rim_width_m):
                hits.append((h, f"the pot rim{where}"))
        if s.floor_z_m is not None and s.floor_z_m + off[2] - tip[2] > tol:
            hits.append((s.floor_z_m + off[2] - tip[2], f"the bench floor{where}"))
        for box in s.solids:
            lo = np.asarray(box.min_m, float) + off
            hi = np.asarray(box.max_m, float) + off
            h_top, h_bottom = hi[2] - tip[2], lo[2] - tip[2]
            if h_top > tol and h_bottom < top and _rect_overlaps_box(tip, c, n, half_x, half_y, lo, hi):
                hits.append((min(h_top, top), f"a {box.kind.replace('_', ' ')}{where}"))
    return hits


def check_grasp(parts: Sequence[WorldPart], tip_m: Sequence[float] | np.ndarray, closing_dir: Sequence[float] | np.ndarray,
                ee: EndEffector | None = None, *, lamina_height_m: float | None = None) -> GraspCheck:
    """Descend the tool along world −Z to `tip_m` (fingertip centre, the judged frame, metres),
    closing along `closing_dir` (horizontal), and decide the grasp.

    `lamina_height_m`: where above the final tips the tool expects the target lamina (default the
    end effector's grasp depth: the planner's point is on the lamina, the tips go that far below).
    The target is the leaf at the pinch (within 1.5 mm of the tool axis) nearest that height.
    """
    ee = ee or EndEffector()
    expect_h = ee.grasp_depth_m if lamina_height_m is None else lamina_height_m
    tip = np.asarray(tip_m, float)
    c, n = tool_axes(closing_dir)
    a, b, t = ee.jaw_opening_m / 2, ee.pad_width_m / 2, ee.finger_thickness_m
    tol, slot, top = ee.tip_tolerance_m, ee.slot_depth_m, ee.sweep_top_m
    reach = max(ee.reach_m, ee.stem_clearance_mm / 1000.0 + 0.002)
    g = _gather(parts, tip, c, n, reach)
    cell_mm2 = (g.spacing_m * 1000.0) ** 2
    labels = [p.label for p in parts]

    def name(key: int) -> str:
        part = labels[key >> 20]
        return f"leaf {key & 0xFFFFF}" + (f" of {part}" if part else "")

    lx, ly, lh = g.leaf_xyh[:, 0], g.leaf_xyh[:, 1], g.leaf_xyh[:, 2]
    in_slot_xy = (np.abs(lx) <= a) & (np.abs(ly) <= b)
    in_finger_xy = (np.abs(lx) > a) & (np.abs(lx) <= a + t) & (np.abs(ly) <= b)
    in_sweep_h = (lh >= -tol) & (lh <= top)

    # ---- the target: the leaf at the pinch nearest the expected lamina height ------------------
    pinch_r = 1.5 * g.spacing_m + 0.0005
    axis = np.hypot(lx, ly) <= pinch_r
    axis &= (lh >= -tol - 0.05) & (lh <= slot + 0.05)
    target: int | None = None
    lamina_h = math.nan
    if axis.any():
        keys = np.unique(g.leaf_key[axis])
        heights = {int(k): float(np.median(lh[axis & (g.leaf_key == k)])) for k in keys}
        target = min(heights, key=lambda k: (abs(heights[k] - expect_h), k))
        lamina_h = heights[target]
    is_target = g.leaf_key == target if target is not None else np.zeros(len(lh), bool)
    target_slot = is_target & in_slot_xy & (lh >= -tol - 0.05) & (lh <= slot + 0.05)
    # The target is in the slot once the tips have passed its lowest point under the slot.
    lamina_in_h = float(lh[target_slot].min()) if target_slot.any() else -tol
    target_id = None if target is None else target & 0xFFFFF
    target_label = None if target is None else labels[target >> 20]
    common: dict[str, object] = dict(target_part=target_label, leaf_id=target_id,
                                     lamina_height_mm=None if target is None else lamina_h * 1000.0)
    if target_slot.any():
        nx, ny = max(1, round(2 * a / 0.001)), max(1, round(2 * b / 0.001))
        p = g.leaf_xyh[target_slot]
        bx = np.clip(((p[:, 0] + a) / (2 * a) * nx).astype(int), 0, nx - 1)
        by = np.clip(((p[:, 1] + b) / (2 * b) * ny).astype(int), 0, ny - 1)
        cells = np.zeros((nx, ny), bool)
        cells[bx, by] = True
        common["coverage"] = float(cells.mean())

    # ---- blocked ------------------------------------------------------------------------------
    other = ~is_target
    blockers: list[tuple[float, str, float | None]] = []  # (height, what, area mm²)
    under_finger = other & in_finger_xy & in_sweep_h & (lh > lamina_in_h + tol)
    over_slot = other & in_slot_xy & (lh > slot) & (lh <= top)
    for mask, where in ((under_finger, "under a finger"), (over_slot, "above the slot (the needle guide meets it)")):
        for key in np.unique(g.leaf_key[mask]):
            sel = mask & (g.leaf_key == key)
            area = float(sel.sum()) * cell_mm2
            if area >= ee.min_leaf_contact_mm2:
                blockers.append((float(lh[sel].max()), f"{name(int(key))} {where}", area))
    tx, ty, th = g.tube_xyh[:, 0], g.tube_xyh[:, 1], g.tube_xyh[:, 2]
    tube_foot = (np.abs(tx) <= a + t) & (np.abs(ty) <= b)
    tube_finger = tube_foot & (np.abs(tx) > a) & (th > tol) & (th <= top)
    tube_guide = tube_foot & (np.abs(tx) <= a) & (th > slot) & (th <= top)
    if tube_finger.any():
        blockers.append((float(th[tube_finger].max()), "a stem under a finger", None))
    if tube_guide.any():
        blockers.append((float(th[tube_guide].max()), "a stem above the slot (the needle guide meets it)", None))
    blockers.extend((h, what, None) for h, what in _rigid_hits(parts, tip, c, n, ee))
    in_slot_close = in_slot_xy & (lh >= -tol) & (lh <= slot)
    leaves_in = tuple(sorted({int(k) & 0xFFFFF for k in np.unique(g.leaf_key[in_slot_close])}))
    common["leaves_in_slot"] = leaves_in
    if blockers:
        h_hit, what, hit_area = max(blockers, key=lambda x: x[0])
        return GraspCheck("blocked", f"{what} is hit {1000 * h_hit:.0f} mm above the final fingertips, before the "
                          "target lamina is in the slot: the fingers close on air",
                          blocked_by=what, blocked_area_mm2=hit_area, **common)  # type: ignore[arg-type]

    # ---- double -------------------------------------------------------------------------------
    if target is not None:
        for key in np.unique(g.leaf_key[in_slot_close & other]):
            sel = in_slot_close & (g.leaf_key == key)
            area = float(sel.sum()) * cell_mm2
            if area >= ee.min_leaf_contact_mm2:
                gap = 2 * ee.leaf_thickness_m + ee.pads_m
                side = "below" if float(np.median(lh[sel])) < lamina_h else "above"
                return GraspCheck("double", f"{name(int(key))} lies in the slot {side} the target ({area:.0f} mm²): "
                                  "the pads stall on two leaves", gap_m=gap, **common)  # type: ignore[arg-type]

    # ---- miss (a bare stem in the slot still stalls the pads: that is a stem) -------------------
    tube_slot = tube_foot & (np.abs(tx) <= a) & (th >= -tol) & (th <= slot)
    if target is None and not tube_slot.any():
        return GraspCheck("miss", "no leaf tissue between the fingers", **common)  # type: ignore[arg-type]
    if target is None:
        radius = float(g.tube_radius_m[tube_slot].max())
        return GraspCheck("stem", f"a stem in the slot ({2000 * radius:.1f} mm thick) and no leaf: the pads stall on "
                          "it", gap_m=2 * radius + ee.pads_m, **common)  # type: ignore[arg-type]

    # ---- edge: Lipschitz bound from the samples near the axis (edge distance changes ≤ 1 mm/mm)
    near = is_target & (np.hypot(lx, ly) <= pinch_r) & (np.abs(lh - lamina_h) <= 0.005)
    d_mm = np.hypot(lx[near], ly[near]) * 1000.0
    edge = float(np.max(g.leaf_edge_mm[near] - d_mm)) if near.any() else 0.0
    common["edge_mm"] = edge
    stem_d = np.linalg.norm(g.tube_xyh - np.array([0.0, 0.0, lamina_h]), axis=1) * 1000.0
    stem_mm = float(stem_d.min()) if len(stem_d) else math.inf
    common["stem_mm"] = None if not math.isfinite(stem_mm) else stem_mm
    fit = g.leaf_xyh[target_slot]
    tilt, curl = 0.0, 0.0
    if len(fit) >= 6:
        design = np.stack([np.ones(len(fit)), fit[:, 0], fit[:, 1], fit[:, 0] ** 2], axis=1)
        coef = np.linalg.lstsq(design, fit[:, 2], rcond=None)[0]
        tilt = math.degrees(math.atan(math.hypot(coef[1], coef[2])))
        curl = abs(float(coef[3])) * a * a * 1000.0
    common["tilt_deg"], common["curl_mm"] = tilt, curl
    if edge < ee.edge_margin_mm:
        return GraspCheck("edge", f"pinch {edge:.1f} mm from {name(target)}'s true outline (needs "
                          f"{ee.edge_margin_mm:.1f} mm): it slips out", **common)  # type: ignore[arg-type]

    # ---- stem ---------------------------------------------------------------------------------
    if tube_slot.any() or stem_mm < ee.stem_clearance_mm:
        pick = tube_slot if tube_slot.any() else stem_d == stem_mm
        radius = float(g.tube_radius_m[pick].max())
        where = "in the slot" if tube_slot.any() else f"{stem_mm:.1f} mm from the pinch (needs {ee.stem_clearance_mm:g} mm)"
        return GraspCheck("stem", f"a stem {where} ({2000 * radius:.1f} mm thick): the pads stall on it",
                          gap_m=2 * radius + ee.pads_m, **common)  # type: ignore[arg-type]

    # ---- tilt, curl, depth --------------------------------------------------------------------
    if tilt > ee.max_tilt_deg:
        return GraspCheck("tilt", f"lamina tilted {tilt:.1f}° across the slot (at most {ee.max_tilt_deg:.1f}°): "
                          "a pad pushes it away", **common)  # type: ignore[arg-type]
    if curl > ee.max_curl_mm:
        return GraspCheck("curl", f"lamina bends {curl:.1f} mm across the slot (at most {ee.max_curl_mm:g} mm): "
                          "the pads fold it", **common)  # type: ignore[arg-type]
    if not (-tol <= lamina_h <= slot):
        where = "below the fingertips" if lamina_h < -tol else "above the slot"
        return GraspCheck("depth", f"the lamina is {abs(1000 * lamina_h):.0f} mm {where} at the pinch",
                          **common)  # type: ignore[arg-type]
    return GraspCheck("held", f"{name(target)} across the slot, pinch {edge:.1f} mm inside its outline",
                      gap_m=ee.leaf_thickness_m + ee.pads_m, **common)  # type: ignore[arg-type]
