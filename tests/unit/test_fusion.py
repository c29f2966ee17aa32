"""Fusion geometry against analytic shapes: ray-cast planes, discs and spheres with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.fusion import fit_plane, leaf_properties, signed_distance_field
from shared.calibration import StereoCalibration

CALIB = StereoCalibration(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5, baseline_m=0.08)
RADIUS_M = 0.05


def _rays(calib: StereoCalibration) -> np.ndarray:
    """Per-pixel camera rays with unit z, (H, W, 3) float64: a hit at ray parameter t has depth t."""
    xy = calib.ray_directions().astype(np.float64)
    return np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2)


def _tilted_normal(deg: float) -> np.ndarray:
    """The camera-facing normal (0, 0, -1) turned by `deg` about the camera x axis."""
    a = np.radians(deg)
    return np.array([0.0, np.sin(a), -np.cos(a)])


def plane_disc(
    calib: StereoCalibration, centre_m: tuple[float, float, float], normal: np.ndarray, radius_m: float = RADIUS_M
) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the plane through `centre_m` with `normal` (float32) and the mask of the metric disc on it.

    The mask is the disc's exact projection: each pixel's ray is cast onto the plane and kept when
    its hit lies within `radius_m` of the centre, measured on the plane.
    """
    rays = _rays(calib)
    centre = np.asarray(centre_m, np.float64)
    t = (normal @ centre) / (rays @ normal)
    hits = rays * t[..., None]
    mask = np.linalg.norm(hits - centre, axis=2) <= radius_m
    return t.astype(np.float32), mask


def sphere_cap(
    calib: StereoCalibration, apex_m: float, sphere_radius_m: float, cap_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the near side of a sphere on the optical axis (apex at depth `apex_m`) and its cap mask."""
    rays = _rays(calib)
    centre = np.array([0.0, 0.0, apex_m + sphere_radius_m])
    rc = rays @ centre
    rr = np.sum(rays * rays, axis=2)
    disc = rc * rc - rr * (centre @ centre - sphere_radius_m**2)
    with np.errstate(invalid="ignore"):
        t = (rc - np.sqrt(disc)) / rr
    hits = rays * t[..., None]
    mask = (disc > 0) & (np.hypot(hits[..., 0], hits[..., 1]) <= cap_radius_m)
    return np.where(mask, t, np.nan).astype(np.float32), mask


def pixel_disc(shape: tuple[int, int], centre_px: tuple[float, float], radius_px: float) -> np.ndarray:
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return (xs - centre_px[0]) ** 2 + (ys - centre_px[1]) ** 2 <= radius_px**2


def angle_deg(a: tuple[float, float, float] | np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, np.float64)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0, 55.0])
def test_tilted_disc_on_axis(tilt_deg):
    normal = _tilted_normal(tilt_deg)
    centre = (0.0, 0.0, 0.5)
    depth, mask = plane_disc(CALIB, centre, normal)
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    assert leaf.id == 1 and leaf.pixels == mask.sum() == leaf.valid_depth_pixels
    assert angle_deg(leaf.normal, normal) < 1.0
    assert leaf.normal[2] < 0  # faces the camera
    assert leaf.plane_residual_mm < 0.01
    assert leaf.area_cm2 == pytest.approx(np.pi * RADIUS_M**2 * 1e4, rel=0.03)
    # Within a few mm; the exact centre is test_centroid_is_the_area_centroid.
    assert np.linalg.norm(np.subtract(leaf.centroid_m, centre)) < 0.1 * RADIUS_M
    assert leaf.occlusion_ratio == 0.0 and not leaf.touches_border
    ys, xs = np.nonzero(mask)
    assert leaf.centroid_px == pytest.approx((xs.mean(), ys.mean()), abs=1e-6)
    assert leaf.bbox_px == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert leaf.mean_distance_m == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize("centre, tilt_deg", [((0.2, 0.0, 0.5), 0.0), ((0.18, -0.1, 0.5), 30.0)])
def test_off_axis_disc_area(centre, tilt_deg):
    normal = _tilted_normal(tilt_deg)
    depth, mask = plane_disc(CALIB, centre, normal)
    assert not mask[:, 0].any() and not mask[:, -1].any() and not mask[0].any() and not mask[-1].any()
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    assert angle_deg(leaf.normal, normal) < 1.0  # the geometry is fine, only the area is off
    assert leaf.area_cm2 == pytest.approx(np.pi * RADIUS_M**2 * 1e4, rel=0.03)


@pytest.mark.parametrize("tilt_deg", [0.0, 55.0])
def test_centroid_is_the_area_centroid(tilt_deg):
    centre = (0.0, 0.0, 0.5)
    depth, mask = plane_disc(CALIB, centre, _tilted_normal(tilt_deg))
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    assert np.linalg.norm(np.subtract(leaf.centroid_m, centre)) < 0.5e-3


def test_fit_plane_on_exact_points():
    rng = np.random.default_rng(0)
    normal = _tilted_normal(40.0)
    basis = np.linalg.svd(normal[None, :])[2][1:]  # two unit vectors in the plane
    pts = np.array([0.0, 0.05, 0.6]) + rng.uniform(-0.03, 0.03, (500, 2)) @ basis
    centroid, n, residual = fit_plane(pts)
    assert angle_deg(n, normal) < 1e-6 and residual < 1e-12
    np.testing.assert_allclose(centroid, pts.mean(axis=0))
    assert n[2] < 0  # whatever sign the SVD picks, the normal faces the camera


def test_holes_in_depth_are_the_occlusion_ratio():
    normal = _tilted_normal(30.0)
    depth, mask = plane_disc(CALIB, (0.0, 0.0, 0.5), normal)
    holes = np.zeros_like(mask)
    holes[200:230, 300:360] = True  # an occluding band
    holes &= mask
    holes |= mask & (np.random.default_rng(1).random(mask.shape) < 0.1)  # scattered dropouts
    depth[holes] = np.nan
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    assert leaf.occlusion_ratio == pytest.approx(holes.sum() / mask.sum(), abs=1e-9)
    assert leaf.pixels == mask.sum() and leaf.valid_depth_pixels == (mask & ~holes).sum()
    # The area stands for the whole mask, not only the part with depth.
    assert leaf.area_cm2 == pytest.approx(np.pi * RADIUS_M**2 * 1e4, rel=0.03)
    assert angle_deg(leaf.normal, normal) < 1.0


def test_leaf_without_usable_depth_is_dropped():
    depth, mask = plane_disc(CALIB, (0.0, 0.0, 0.5), _tilted_normal(0.0))
    labels = mask.astype(np.uint16)
    labels[10:20, 10:20] = 2
    depth[10:20, 10:20] = np.nan
    depth[10, 10:19] = 0.5  # 9 points: too few to fit a plane
    assert [leaf.id for leaf in leaf_properties(labels, depth, CALIB)] == [1]
    assert leaf_properties(np.zeros((4, 4), np.uint16), np.ones((4, 4), np.float32), CALIB) == []


@pytest.mark.parametrize(
    "x0, x1, y0, y1, touches",
    [
        (1, 30, 100, 130, True),  # within BORDER_MARGIN_PX of the left edge
        (2, 30, 100, 130, False),
        (600, 639, 100, 130, True),  # last column 638: within the margin of the right edge
        (600, 638, 100, 130, False),
        (100, 130, 0, 30, True),
        (100, 130, 450, 480, True),
        (100, 130, 200, 477, False),
    ],
)
def test_touches_border(x0, x1, y0, y1, touches):
    labels = np.zeros((CALIB.height, CALIB.width), np.uint16)
    labels[y0:y1, x0:x1] = 1
    depth = np.full(labels.shape, 0.5, np.float32)
    (leaf,) = leaf_properties(labels, depth, CALIB)
    assert leaf.touches_border is touches


def test_disc_cut_by_the_image_edge_touches_the_border():
    depth, mask = plane_disc(CALIB, (-0.25, 0.0, 0.5), _tilted_normal(20.0))
    assert mask[:, 0].any()
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    assert leaf.touches_border and leaf.bbox_px[0] == 0


def test_clearance_and_extent_of_two_discs():
    shape = (CALIB.height, CALIB.width)
    c1, r1, c2, r2 = (200.0, 240.0), 40.0, (330.0, 250.0), 30.0
    labels = np.zeros(shape, np.uint16)
    labels[pixel_disc(shape, c1, r1)] = 1
    labels[pixel_disc(shape, c2, r2)] = 3  # ids need not be contiguous
    depth = np.full(shape, 0.45, np.float32)
    leaves = {leaf.id: leaf for leaf in leaf_properties(labels, depth, CALIB)}
    assert sorted(leaves) == [1, 3]
    gap = float(np.hypot(c2[0] - c1[0], c2[1] - c1[1]))
    # Clearance: centroid to the nearest outline pixel of the other leaf; extent: to its own farthest.
    assert leaves[1].clearance_px == pytest.approx(gap - r2, abs=1.0)
    assert leaves[3].clearance_px == pytest.approx(gap - r1, abs=1.0)
    assert leaves[1].extent_px == pytest.approx(r1, abs=1.0)
    assert leaves[3].extent_px == pytest.approx(r2, abs=1.0)
    assert leaves[1].centroid_px == pytest.approx(c1, abs=0.05)
    # A lone leaf has nothing to keep clear of: its clearance is the image diagonal.
    (alone,) = leaf_properties((labels == 1).astype(np.uint16), depth, CALIB)
    assert alone.clearance_px == pytest.approx(np.hypot(*shape))


def test_axis_angle_follows_the_long_side():
    labels = np.zeros((CALIB.height, CALIB.width), np.uint16)
    ys, xs = np.mgrid[: CALIB.height, : CALIB.width]
    angle = np.radians(30.0)
    along = (xs - 320) * np.cos(angle) + (ys - 240) * np.sin(angle)
    across = -(xs - 320) * np.sin(angle) + (ys - 240) * np.cos(angle)
    labels[(np.abs(along) < 120) & (np.abs(across) < 25)] = 1
    (leaf,) = leaf_properties(labels, np.full(labels.shape, 0.5, np.float32), CALIB)
    # The axis is a line: 30 degrees and -150 degrees are the same answer.
    assert np.degrees(leaf.axis_angle_rad) % 180.0 == pytest.approx(30.0, abs=0.5)


def test_sphere_cap_has_the_analytic_residual():
    sphere_r, cap_r = 0.1, 0.04
    depth, mask = sphere_cap(CALIB, 0.45, sphere_r, cap_r)
    (leaf,) = leaf_properties(mask.astype(np.uint16), depth, CALIB)
    # RMS distance of a paraboloid cap z = rho^2 / 2R over a disc of radius a to its best plane:
    # a^2 / (4 sqrt(3) R). Pixel sampling and the sphere's higher-order terms shift it by a few %.
    expected_mm = cap_r**2 / (4 * np.sqrt(3) * sphere_r) * 1000
    assert leaf.plane_residual_mm == pytest.approx(expected_mm, rel=0.1)
    assert angle_deg(leaf.normal, np.array([0.0, 0.0, -1.0])) < 1.0
    # Flat is the other end of the same scale.
    flat_depth, flat_mask = plane_disc(CALIB, (0.0, 0.0, 0.45), _tilted_normal(0.0), cap_r)
    (flat,) = leaf_properties(flat_mask.astype(np.uint16), flat_depth, CALIB)
    assert flat.plane_residual_mm < 0.01 < 1.0 < leaf.plane_residual_mm


def test_half_resolution_inputs_report_full_resolution_pixels():
    """`to_full`: the same analytic scene cast at half resolution gives the full-resolution answers."""
    half = CALIB.scaled(0.5)
    normal = _tilted_normal(30.0)

    def scene(calib: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
        depth_a, mask_a = plane_disc(calib, (-0.03, 0.0, 0.5), normal, 0.04)
        depth_b, mask_b = plane_disc(calib, (0.1, 0.02, 0.48), normal, 0.03)
        labels = np.zeros(mask_a.shape, np.uint16)
        labels[mask_a] = 1
        labels[mask_b] = 2
        return labels, np.where(mask_b, depth_b, depth_a)

    full = {leaf.id: leaf for leaf in leaf_properties(*scene(CALIB), CALIB)}
    small = {leaf.id: leaf for leaf in leaf_properties(*scene(half), half, to_full=2.0)}
    assert sorted(full) == sorted(small) == [1, 2]
    for leaf_id in (1, 2):
        f, s = full[leaf_id], small[leaf_id]
        assert s.pixels == pytest.approx(f.pixels, rel=0.03)
        assert s.valid_depth_pixels == pytest.approx(f.valid_depth_pixels, rel=0.03)
        assert s.centroid_px == pytest.approx(f.centroid_px, abs=0.5)
        assert s.bbox_px == pytest.approx(f.bbox_px, abs=2)
        assert s.extent_px == pytest.approx(f.extent_px, abs=2.0)
        assert s.clearance_px == pytest.approx(f.clearance_px, abs=2.0)
        assert s.area_cm2 == pytest.approx(f.area_cm2, rel=0.02)
        assert s.centroid_m == pytest.approx(f.centroid_m, abs=1e-3)
        assert angle_deg(s.normal, np.asarray(f.normal)) < 0.5
        assert s.touches_border == f.touches_border


def test_half_resolution_border_margin_is_in_full_pixels():
    half = CALIB.scaled(0.5)
    labels = np.zeros((half.height, half.width), np.uint16)
    depth = np.full(labels.shape, 0.5, np.float32)
    labels[50:80, 1:20] = 1  # column 1 at half size is column 2..3 at full size: clear of the margin
    assert not leaf_properties(labels, depth, half, to_full=2.0)[0].touches_border
    labels[50:80, 0] = 1
    assert leaf_properties(labels, depth, half, to_full=2.0)[0].touches_border


def test_signed_distance_field_sign_convention():
    veg = np.zeros((60, 80), bool)
    veg[20:41, 10:31] = True  # a 21x21 leaf, rows 20..40, columns 10..30
    sdf = signed_distance_field(veg)
    assert sdf.dtype == np.float32 and sdf.shape == veg.shape
    assert (sdf[veg] < 0).all() and (sdf[~veg] > 0).all()  # negative inside, positive in free space
    assert sdf[30, 31] == pytest.approx(1.0)  # first free pixel right of the leaf
    assert sdf[30, 30] == pytest.approx(-1.0)  # last leaf pixel
    assert sdf[30, 50] == pytest.approx(20.0)  # 20 px right of the edge
    assert sdf[30, 20] == pytest.approx(-11.0)  # the centre: 11 px to the nearest free pixel
    assert sdf[30, 20] == sdf[veg].min()
