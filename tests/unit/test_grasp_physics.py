"""The grasp physics on hand-built worlds whose answer follows by hand from the end effector's
dimensions (jaw opening 30 mm, pads 10 mm, fingers 4 mm, slot 12 mm, tips 6 mm below the point)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.grasp_physics import EndEffector, GraspCheck, Surfaces, WorldPart, check_grasp
from services.sim.plant import SolidBox, TubeSpec, sample_tube

EE = EndEffector()
SPACING = 0.001
Z_LEAF = 0.10  # the target lamina's height (world z up, m)
X_AXIS = (1.0, 0.0, 0.0)


def rect_leaf(leaf_id: int, x_mm: tuple[float, float], y_mm: tuple[float, float], z_m: float,
              tilt_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat rectangular leaf on a 1 mm grid (xy in mm), tilted about the Y axis through x = 0;
    its true edge distance is the distance to the nearest side, in mm."""
    xs = np.arange(x_mm[0], x_mm[1] + 0.5, 1.0)
    ys = np.arange(y_mm[0], y_mm[1] + 0.5, 1.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    edge = np.minimum.reduce([gx - x_mm[0], x_mm[1] - gx, gy - y_mm[0], y_mm[1] - gy])
    t = math.radians(tilt_deg)
    xyz = np.stack([gx * math.cos(t) / 1000.0, gy / 1000.0, z_m + gx * math.sin(t) / 1000.0], axis=1)
    return xyz.astype(np.float32), np.full(len(gx), leaf_id, np.int32), edge.astype(np.float32)


def world(*leaves: tuple[np.ndarray, np.ndarray, np.ndarray], tubes: tuple[TubeSpec, ...] = (),
          solids: tuple[SolidBox, ...] = ()) -> list[WorldPart]:
    tube_pts = [sample_tube(t, SPACING, 0) for t in tubes]
    surfaces = Surfaces(
        spacing_m=SPACING,
        leaf_xyz=np.concatenate([leaf[0] for leaf in leaves]),
        leaf_id=np.concatenate([leaf[1] for leaf in leaves]),
        leaf_edge_mm=np.concatenate([leaf[2] for leaf in leaves]),
        tube_xyz=np.concatenate([p.xyz for p in tube_pts]) if tube_pts else np.zeros((0, 3), np.float32),
        tube_radius_m=np.concatenate([np.full(len(p.xyz), t.radius_m, np.float32) for p, t in zip(tube_pts, tubes, strict=True)])
        if tube_pts else np.zeros(0, np.float32),
        solids=solids,
    )
    return [WorldPart(surfaces, (0.0, 0.0, 0.0), "hand")]


def grasp(parts: list[WorldPart], x_mm: float = 0.0, closing: tuple[float, float, float] = X_AXIS) -> GraspCheck:
    """The tool aimed at (x, 0) on the lamina: the fingertips 6 mm below it."""
    return check_grasp(parts, (x_mm / 1000.0, 0.0, Z_LEAF - EE.grasp_depth_m), closing, EE)


BIG = ((-60.0, 60.0), (-60.0, 60.0))


def test_thresholds_follow_from_the_end_effector() -> None:
    assert EE.edge_margin_mm == pytest.approx(3 * math.sqrt(2) + 2 + 2, abs=1e-9)  # 8.24 mm
    assert EE.stem_clearance_mm == pytest.approx(12.0)
    assert EE.max_tilt_deg == pytest.approx(math.degrees(math.atan(6 / 15)))
    assert set(EE.thresholds()) >= {"edge_margin_mm", "stem_clearance_mm", "max_tilt_deg", "max_curl_mm"}


def test_a_flat_leaf_interior_is_held_at_one_leaf_thickness() -> None:
    check = grasp(world(rect_leaf(1, *BIG, Z_LEAF)))
    assert check.rule == "held", check.reason
    assert check.leaf_id == 1 and check.edge_mm == pytest.approx(60.0)
    assert check.gap_m == pytest.approx(EE.leaf_thickness_m + EE.pads_m)
    assert check.lamina_height_mm == pytest.approx(6.0, abs=0.01) and check.tilt_deg == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("above_mm", [50.0, 100.0])
def test_a_leaf_overhanging_above_and_to_the_side_is_blocked(above_mm: float) -> None:
    # A neighbour's leaf 5–10 cm above the point whose near edge is 12 mm to the side, along the
    # closing axis: the finger (15–19 mm out) passes under it on the way down.
    over = rect_leaf(2, (12.0, 90.0), (-40.0, 40.0), Z_LEAF + above_mm / 1000.0)
    check = grasp(world(rect_leaf(1, *BIG, Z_LEAF), over))
    assert check.rule == "blocked", check.reason
    assert check.blocked_by is not None and "leaf 2" in check.blocked_by and "under a finger" in check.blocked_by
    assert check.gap_m is None  # the fingers close on air
    # The same leaf beyond the fingers' outer faces (19 mm) is not in the way.
    clear = rect_leaf(2, (21.0, 90.0), (-40.0, 40.0), Z_LEAF + above_mm / 1000.0)
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF), clear)).rule == "held"
    # A leaf right over the slot meets the needle guide.
    roof = rect_leaf(2, (-8.0, 8.0), (-8.0, 8.0), Z_LEAF + above_mm / 1000.0)
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF), roof)).rule == "blocked"


def test_a_second_leaf_three_mm_below_in_the_slot_is_double() -> None:
    below = rect_leaf(2, *BIG, Z_LEAF - 0.003)
    check = grasp(world(rect_leaf(1, *BIG, Z_LEAF), below))
    assert check.rule == "double", check.reason
    assert check.leaf_id == 1 and set(check.leaves_in_slot) == {1, 2}
    assert check.gap_m == pytest.approx(2 * EE.leaf_thickness_m + EE.pads_m)
    # 10 mm below, the second leaf is under the fingertips' final height (6 mm): held.
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF), rect_leaf(2, *BIG, Z_LEAF - 0.010))).rule == "held"


@pytest.mark.parametrize(("edge_mm", "rule"), [(7.0, "edge"), (9.0, "held")])
def test_the_edge_margin_is_eight_mm(edge_mm: float, rule: str) -> None:
    leaf = rect_leaf(1, (-60.0, edge_mm), (-60.0, 60.0), Z_LEAF)
    check = grasp(world(leaf), closing=(0.0, 1.0, 0.0))
    assert check.rule == rule, check.reason
    assert check.edge_mm == pytest.approx(edge_mm, abs=0.01)
    # Closing across the margin (one finger off the leaf) changes nothing: the pinch decides.
    assert grasp(world(leaf)).rule == rule


def test_a_stem_eight_mm_away_fails_and_fourteen_passes() -> None:
    def stem_at(gap_mm: float) -> TubeSpec:
        r = 0.0015
        y = gap_mm / 1000.0 + r  # its surface `gap_mm` from the pinch, lying at the lamina's height
        return TubeSpec((-0.05, y, Z_LEAF), (0.0, y, Z_LEAF), (0.05, y, Z_LEAF), r, (0.0, 0.0, 0.0))

    near = grasp(world(rect_leaf(1, *BIG, Z_LEAF), tubes=(stem_at(8.0),)))
    assert near.rule == "stem", near.reason
    assert near.stem_mm == pytest.approx(8.0, abs=0.6)
    assert near.gap_m is not None and near.gap_m == pytest.approx(0.003 + EE.pads_m)
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF), tubes=(stem_at(14.0),))).rule == "held"


def test_a_steep_leaf_fails_tilt() -> None:
    steep = grasp(world(rect_leaf(1, *BIG, Z_LEAF, tilt_deg=40.0)))
    assert steep.rule == "tilt", steep.reason
    assert steep.tilt_deg == pytest.approx(40.0, abs=0.5)
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF, tilt_deg=15.0))).rule == "held"


def test_a_tray_rim_under_the_descending_fingers_is_blocked() -> None:
    # A tray wall whose top is 2 mm under the lamina, 4 mm above the final fingertips, at 16–20 mm
    # along the closing axis: under a finger.
    rim = SolidBox((0.016, -0.1, 0.0), (0.020, 0.1, Z_LEAF - 0.002), "tray_rim")
    check = grasp(world(rect_leaf(1, *BIG, Z_LEAF), solids=(rim,)))
    assert check.rule == "blocked" and check.blocked_by is not None and "tray rim" in check.blocked_by
    # Turned 90°, the fingers straddle nothing: the wall is 16 mm away across them (pads ±5 mm).
    assert grasp(world(rect_leaf(1, *BIG, Z_LEAF), solids=(rim,)), closing=(0.0, 1.0, 0.0)).rule == "held"


def test_no_leaf_is_a_miss_and_a_wrong_depth_is_depth() -> None:
    assert grasp(world(rect_leaf(1, (30.0, 60.0), (-60.0, 60.0), Z_LEAF))).rule == "miss"
    parts = world(rect_leaf(1, *BIG, Z_LEAF))
    # The tips stop 10 mm above the lamina (a plan 16 mm too shallow): nothing to close on.
    high = check_grasp(parts, (0.0, 0.0, Z_LEAF + 0.010), X_AXIS, EE)
    assert high.rule == "depth" and high.lamina_height_mm == pytest.approx(-10.0, abs=0.01)
