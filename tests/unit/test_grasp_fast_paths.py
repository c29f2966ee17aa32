"""The grasp stage's vectorised paths give exactly what the plain formulations they replaced give.

Each reference below is the straightforward version (the one the planner ran before it was made
faster); the fast code must agree bit for bit, so no plan changes with the speed-up.
`python -m bench.grasp_stage_profile ab` checks the same on whole perceived scenes.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.grasp.candidates import _encode_offsets, extract_patches, top_candidates
from services.grasp.config import GraspConfig
from services.grasp.corridor import (
    CorridorCheck,
    CorridorRule,
    Descent,
    FingerRule,
    _distinct_triples,
    _exact_heights,
    _height_band,
    _inlier_counts,
    _project,
    check_corridor,
    check_fingers,
    closing_axis,
)
from services.grasp.leaf_selection import graspable_area_mm2, pareto_front
from services.grasp.masks import nonzero_2d
from services.grasp.score_maps import (
    MAP_NAMES,
    ScoreMaps,
    _camera_terms,
    _edge_reference_mm,
    _hypot32,
    _plane_slopes,
    compute_score_maps,
    lamina_edge_distance_px,
    lamina_extent,
)
from shared.calibration import StereoCalibration
from shared.patch_spec import PATCH_CHANNELS, PATCH_SIZE_PX, encode_relative_depth
from shared.scene import LeafProperties

CAL = StereoCalibration(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5, baseline_m=0.08)


def _blobby_leaf(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A tilted, wavy leaf (label 1) with holes and stereo gaps, a neighbour (label 2) above it."""
    vv, uu = np.mgrid[0:CAL.height, 0:CAL.width].astype(np.float32)
    depth = (0.40 + 0.0004 * (uu - 320) + 0.002 * np.sin(uu / 17.0) * np.cos(vv / 23.0)).astype(np.float32)
    labels = np.zeros(depth.shape, np.uint16)
    labels[((uu - 320) / 150) ** 2 + ((vv - 240) / 110) ** 2 < 1] = 1
    labels[((uu - 420) / 40) ** 2 + ((vv - 200) / 30) ** 2 < 1] = 2
    depth[labels == 2] -= 0.03
    for _ in range(12):  # holes in the mask and in the depth
        cx, cy, r = rng.integers(200, 440), rng.integers(150, 330), rng.integers(3, 12)
        hole = (uu - cx) ** 2 + (vv - cy) ** 2 < r * r
        if rng.random() < 0.5:
            labels[hole] = 0
        else:
            depth[hole] = np.nan
    return depth, labels


def _reference_top_candidates(maps: ScoreMaps, count: int, separation_px: float) -> np.ndarray:
    flat = maps.geometric.ravel()
    on_leaf = np.flatnonzero(flat > 0)
    if on_leaf.size > 4000:
        on_leaf = on_leaf[np.argpartition(-flat[on_leaf], 4000)[:4000]]
    pool = on_leaf[np.argsort(-flat[on_leaf], kind="stable")]
    ys, xs = np.divmod(pool, maps.geometric.shape[1])
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    chosen: list[int] = []
    alive = np.ones(len(pool), bool)
    for i in range(len(pool)):
        if not alive[i]:
            continue
        chosen.append(i)
        if len(chosen) == count:
            break
        alive &= np.sum((pts - pts[i]) ** 2, axis=1) >= separation_px * separation_px
    out = pts[chosen].astype(np.int32)
    return out + np.array([maps.x0, maps.y0], np.int32)


def _reference_patches(maps: ScoreMaps, pixels: np.ndarray, footprint_m: float) -> np.ndarray:
    known = maps.mask & np.isfinite(maps.depth_m)
    z_fill = float(np.median(maps.depth_m[known])) if known.any() else 0.4
    h, w = maps.mask.shape
    stack = np.zeros((len(PATCH_CHANNELS), h + 1, w + 1), np.float32)
    stack[0, :h, :w] = maps.depth_m
    stack[0, h, :] = stack[0, :, w] = np.nan
    stack[1, :h, :w] = maps.mask
    for c, name in enumerate(MAP_NAMES, start=2):
        stack[c, :h, :w] = maps.maps[name]
    cu = pixels[:, 0].astype(np.float32) - maps.x0
    cv_ = pixels[:, 1].astype(np.float32) - maps.y0
    z_c = maps.depth_m[np.clip(cv_.astype(np.int64), 0, h - 1), np.clip(cu.astype(np.int64), 0, w - 1)]
    z_c = np.where(np.isfinite(z_c) & (z_c > 0), z_c, z_fill)
    side_px = footprint_m * CAL.fx / z_c
    grid = (np.arange(PATCH_SIZE_PX, dtype=np.float32) + 0.5) / PATCH_SIZE_PX - 0.5
    xs = np.rint(cu[:, None] + grid[None, :] * side_px[:, None]).astype(np.int64)
    ys = np.rint(cv_[:, None] + grid[None, :] * side_px[:, None]).astype(np.int64)
    xs = np.where((xs >= 0) & (xs < w), xs, w)
    ys = np.where((ys >= 0) & (ys < h), ys, h)
    out = np.ascontiguousarray(stack[:, ys[:, :, None], xs[:, None, :]].transpose(1, 0, 2, 3))
    for k in range(len(pixels)):
        out[k, 0] = encode_relative_depth(out[k, 0], float(z_c[k]))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_candidates_and_patches_are_the_plain_versions_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth, labels = _blobby_leaf(rng)
    stem = np.zeros(depth.shape, bool)
    stem[230:250, 100:500] = True
    maps = compute_score_maps(depth, labels, stem, 1, (170, 130, 471, 351), CAL, np.array([0.05, 0.0, 1.0]),
                              GraspConfig())
    # Plateaus: equal scores must keep their (stable) order.
    maps.maps["geometric"] = np.round(maps.geometric * 50) / 50
    for count, separation in ((20, 10.0), (20, 10.1), (5, 0.0), (40, 3.5)):
        got = top_candidates(maps, count, separation)
        assert np.array_equal(got, _reference_top_candidates(maps, count, separation))
    # Candidates at the crop's corners too: their patches reach outside it.
    pixels = np.concatenate([top_candidates(maps, 20, 10.0),
                             np.array([[maps.x0, maps.y0], [maps.x0 + maps.mask.shape[1] - 1, maps.y0 + 5]])])
    got = extract_patches(maps, pixels, CAL, 0.04)
    assert got.dtype == np.float32 and got.shape == (len(pixels), len(PATCH_CHANNELS), 32, 32)
    assert got.tobytes() == _reference_patches(maps, pixels, 0.04).tobytes()


def test_patch_depth_encoding_in_place_is_encode_relative_depth() -> None:
    rng = np.random.default_rng(12)
    rel = rng.normal(0, 0.03, (4, 32, 32))
    rel[0, 0, :6] = [np.nan, -0.0, 0.0, np.inf, -np.inf, 1e300]
    rel[1, 3, :3] = [0.02, -0.02, np.nextafter(0.02, 1.0)]  # at and beyond the clip
    assert _encode_offsets(rel.copy()).tobytes() == encode_relative_depth(rel, 0.0).tobytes()


def _reference_plane_slopes(depth_m: np.ndarray, known: np.ndarray, z_ref_m: float,
                            sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The slope fit as it was written: meshgrids, every moment's product formed on its own, copies."""
    h, w = known.shape
    step = max(1, int(sigma_px // 2.5))
    hs, ws = -(-h // step), -(-w // step)
    m_full = known.astype(np.float32)
    z_full = np.where(known, depth_m - np.float32(z_ref_m), 0.0).astype(np.float32, copy=False) * 1000.0
    if step > 1:
        m = cv2.resize(m_full, (ws, hs), interpolation=cv2.INTER_AREA).astype(np.float64)
        mz = cv2.resize(z_full, (ws, hs), interpolation=cv2.INTER_AREA).astype(np.float64)
    else:
        m, mz = m_full.astype(np.float64), z_full.astype(np.float64)
    u, v = np.meshgrid(np.arange(ws, dtype=np.float64) - ws / 2, np.arange(hs, dtype=np.float64) - hs / 2)

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (0, 0), sigma_px / step)

    s1 = np.maximum(blur(m), 1e-9)
    mu, mv, mean_z = blur(m * u) / s1, blur(m * v) / s1, blur(mz) / s1
    cuu = blur(m * u * u) / s1 - mu * mu
    cvv = blur(m * v * v) / s1 - mv * mv
    cuv = blur(m * u * v) / s1 - mu * mv
    cuz = blur(mz * u) / s1 - mu * mean_z
    cvz = blur(mz * v) / s1 - mv * mean_z
    det = cuu * cvv - cuv * cuv
    ok = (det > 1e-6) & (s1 > 1e-3)
    det = np.where(ok, det, 1.0)
    slopes = []
    for numerator in (cvv * cuz - cuv * cvz, cuu * cvz - cuv * cuz):
        coarse = (np.where(ok, numerator / det, 0.0) / (1000.0 * step)).astype(np.float32)
        full = cv2.resize(coarse, (ws * step, hs * step), interpolation=cv2.INTER_LINEAR)[:h, :w] if step > 1 \
            else coarse
        slopes.append(np.ascontiguousarray(full, dtype=np.float32))
    return slopes[0], slopes[1]


@pytest.mark.parametrize("sigma_px", [1.0, 5.2, 7.5, 12.3])
def test_plane_slopes_broadcast_are_the_meshgrid_version(sigma_px: float) -> None:
    rng = np.random.default_rng(13)
    depth, labels = _blobby_leaf(rng)
    crop = (slice(101, 372), slice(143, 498))  # sides not multiples of the coarse step
    known = (labels[crop] == 1) & np.isfinite(depth[crop])
    got = _plane_slopes(depth[crop], known, 0.4, sigma_px)
    want = _reference_plane_slopes(depth[crop], known, 0.4, sigma_px)
    for g, r in zip(got, want, strict=True):
        assert g.dtype == np.float32 and g.shape == known.shape and g.tobytes() == r.tobytes()


def _reference_score_maps(
    depth_m: np.ndarray,
    labels: np.ndarray,
    stem_mask: np.ndarray,
    leaf_id: int,
    bbox: tuple[int, int, int, int],
    calib: StereoCalibration,
    approach_cam: np.ndarray,
    config: GraspConfig,
    margin_px: int = 24,
) -> ScoreMaps:
    """compute_score_maps as it was written before the in-place rewrite (main at b83a1e5)."""
    h_img, w_img = labels.shape
    x0, y0 = max(0, bbox[0] - margin_px), max(0, bbox[1] - margin_px)
    x1, y1 = min(w_img, bbox[2] + margin_px), min(h_img, bbox[3] + margin_px)
    mask = labels[y0:y1, x0:x1] == leaf_id
    depth = depth_m[y0:y1, x0:x1]
    known = mask & np.isfinite(depth)
    median_m = float(np.median(depth[known])) if known.any() else float("nan")
    z_leaf = median_m if np.isfinite(median_m) else float(config.workspace_depth_m[0])
    z = np.where(known, depth, np.float32(z_leaf)).astype(np.float32, copy=False)  # pixel ↔ metre scales only
    z_per_fx = z / calib.fx  # metres per pixel, for every pixel ↔ millimetre scale below
    sigma_px = max(1.0, config.surface_fit_sigma_mm * 1e-3 * calib.fx / z_leaf)
    dz_du, dz_dv = _reference_plane_slopes(depth, known, z_leaf, sigma_px)  # metres of depth per pixel
    # F as the paper writes it: exp(-5·|grad D|) with D the metric depth map (metres, per pixel).
    # On smooth lamina that is ≈ 1 (a 20° slope at 0.27 mm per pixel: 0.9995); it falls where the
    # surface steps. Tilt itself is scored by the approach term's leaf normal (erratum).
    flatness = np.exp(-config.flatness_alpha * np.sqrt(dz_du * dz_du + dz_dv * dz_dv))
    z_safe = np.maximum(z, 1e-3)
    fx_over_z = calib.fx / z_safe
    gx = dz_du * fx_over_z  # dZ/dX, metres per metre: the surface normal's slope
    gy = dz_dv * (fx_over_z if calib.fy == calib.fx else calib.fy / z_safe)
    v = np.asarray(approach_cam, np.float32)
    v = v / np.linalg.norm(v)
    # The crop's rays and pixel offsets as a row (u) and a column (v), broadcast to the crop.
    rx = ((np.arange(x0, x1, dtype=np.float32) - calib.cx) / calib.fx)[None, :]
    ry = ((np.arange(y0, y1, dtype=np.float32) - calib.cy) / calib.fy)[:, None]
    ray_norm_img, accessibility_img = _camera_terms(labels.shape, calib.width, calib.height, calib.fx, calib.fy,
                                                    calib.cx, calib.cy, config.accessibility_centre_share)
    ray_norm = ray_norm_img[y0:y1, x0:x1]
    approach_ray = np.abs(rx * v[0] + ry * v[1] + v[2]) / ray_norm
    # |n·v| with n ∝ (dZ/dX, dZ/dY, −1), the local normal facing the camera
    approach_normal = np.abs(gx * v[0] + gy * v[1] - v[2]) / np.sqrt(gx * gx + gy * gy + 1.0)
    edge_px = lamina_edge_distance_px(mask)
    edge_mm = edge_px * z_per_fx * 1000.0
    inscribed_radius_mm = float(edge_mm[mask].max()) if mask.any() else 0.0
    # min(1, ·) as a clip: the same values (no NaN here), at a third of np.minimum's cost.
    edge = np.clip(edge_mm / _edge_reference_mm(inscribed_radius_mm, config), -np.inf, 1.0)
    accessibility = accessibility_img[y0:y1, x0:x1].copy()  # a map of its own: clipped in place below
    stem_crop = stem_mask[y0:y1, x0:x1]
    if stem_crop.any():
        d_stem_px = cv2.distanceTransform((~stem_crop).astype(np.uint8), cv2.DIST_L2, 5)
    else:
        # No stem in the crop: measure to the nearest stem pixel anywhere (or treat it as far away).
        d_stem_px = np.full(mask.shape, 1e4, np.float32)
        if stem_mask.any():
            sy, sx = np.nonzero(stem_mask[:: 4, :: 4])
            pts = np.stack([sx * 4, sy * 4], axis=1).astype(np.float32)
            cy_, cx_ = (y0 + y1) / 2, (x0 + x1) / 2
            nearest = pts[np.argmin(np.hypot(pts[:, 0] - cx_, pts[:, 1] - cy_))]
            d_stem_px = _hypot32(np.arange(x0, x1, dtype=np.float32)[None, :] - nearest[0],
                                 np.arange(y0, y1, dtype=np.float32)[:, None] - nearest[1])
    d_stem_mm = d_stem_px * z_per_fx * 1000.0
    stem = 1.0 - np.exp(-config.stem_alpha_per_mm * d_stem_mm)
    w = config.grasp_weights
    a_share = config.approach_ray_share
    approach = a_share * approach_ray + (1.0 - a_share) * approach_normal
    weighted = [(w.flatness, "flatness", flatness), (w.approach, "approach", approach), (w.edge, "edge", edge),
                (w.accessibility, "accessibility", accessibility)]
    active = [(weight, term_map) for weight, name, term_map in weighted if config.uses(name) and weight > 0]
    # Divided by the active weights' sum so S_CV stays in [0, 1] whatever the weights (the paper's sum
    # to 1); clipping instead would flatten every pixel above 1 into one plateau.
    weight_sum = sum(weight for weight, _ in active)
    terms = sum((weight * term_map for weight, term_map in active), np.zeros_like(edge)) / max(weight_sum, 1e-9)
    geometric = terms * (stem if config.uses("stem") else 1.0)
    maps = {
        "flatness": flatness,
        "approach_ray": approach_ray,
        "approach_normal": approach_normal,
        "edge": edge,
        "accessibility": accessibility,
        "stem": stem,
        "geometric": geometric,
    }
    off_leaf = ~mask
    for name, term_map in maps.items():
        # Clipped and zeroed in place: each map is a crop-sized float32 array of its own by now.
        out = np.asarray(term_map, np.float32)
        if out.shape != mask.shape:
            out = np.broadcast_to(out, mask.shape).copy()
        np.clip(out, 0.0, 1.0, out=out)
        np.copyto(out, np.float32(0.0), where=off_leaf)
        maps[name] = out
    return ScoreMaps(x0, y0, mask, depth, maps, edge_mm.astype(np.float32), inscribed_radius_mm, median_m)


@pytest.mark.parametrize("case", ["stems in the crop", "a far stem", "no stem", "fy != fx", "ablated"])
def test_score_maps_in_place_are_the_expression_version_bit_for_bit(case: str) -> None:
    rng = np.random.default_rng(15)
    depth, labels = _blobby_leaf(rng)
    depth[200:210, 250:260] = -0.1  # invalid (negative) depth on the leaf: -0.0 edges off it
    stem = np.zeros(depth.shape, bool)
    if case in ("stems in the crop", "fy != fx", "ablated"):
        stem[230:250, 100:500] = True
    elif case == "a far stem":
        stem[5:20, 600:630] = True
    calib = CAL if case != "fy != fx" else StereoCalibration(width=640, height=480, fx=600.0, fy=590.0, cx=319.5,
                                                           cy=239.5, baseline_m=0.08)
    config = GraspConfig() if case != "ablated" else GraspConfig(without=["flatness"])
    for leaf_id, bbox in ((1, (170, 130, 471, 351)), (2, (380, 170, 461, 231))):
        with np.errstate(over="ignore"):  # the negative depth's stem term overflows in both
            got = compute_score_maps(depth, labels, stem, leaf_id, bbox, calib, np.array([0.05, -0.03, 1.0]), config)
            want = _reference_score_maps(depth, labels, stem, leaf_id, bbox, calib, np.array([0.05, -0.03, 1.0]),
                                         config)
        assert (got.x0, got.y0, got.inscribed_radius_mm, got.median_depth_m) == \
            (want.x0, want.y0, want.inscribed_radius_mm, want.median_depth_m)
        assert got.mask.tobytes() == want.mask.tobytes() and got.edge_mm.tobytes() == want.edge_mm.tobytes()
        assert sorted(got.maps) == sorted(want.maps)
        for name in want.maps:
            assert got.maps[name].dtype == np.float32 and got.maps[name].tobytes() == want.maps[name].tobytes(), name


def test_score_maps_radius_and_accessibility_are_the_plain_ones() -> None:
    """The inscribed radius as a masked max is the max over the gathered leaf pixels, and the
    accessibility map clipped as it is copied is the copy clipped (zero off the leaf)."""
    rng = np.random.default_rng(14)
    depth, labels = _blobby_leaf(rng)
    stem = np.zeros(depth.shape, bool)
    stem[230:250, 100:500] = True
    for leaf_id, bbox in ((1, (170, 130, 471, 351)), (2, (380, 170, 461, 231))):
        maps = compute_score_maps(depth, labels, stem, leaf_id, bbox, CAL, np.array([0.05, 0.0, 1.0]), GraspConfig())
        assert maps.inscribed_radius_mm == float(maps.edge_mm[maps.mask].max()) > 0
        h, w = maps.mask.shape
        _, acc = _camera_terms(labels.shape, CAL.width, CAL.height, CAL.fx, CAL.fy, CAL.cx, CAL.cy,
                               GraspConfig().accessibility_centre_share)
        want = acc[maps.y0: maps.y0 + h, maps.x0: maps.x0 + w].copy()
        np.clip(want, 0.0, 1.0, out=want)
        want[~maps.mask] = 0.0
        assert maps.maps["accessibility"].tobytes() == want.tobytes()


def test_lamina_and_its_edge_distance_are_the_padded_flood_fill() -> None:
    rng = np.random.default_rng(3)
    _, labels = _blobby_leaf(rng)
    for mask in (labels == 1, (labels == 1)[::3, ::3], np.zeros((7, 9), bool), np.ones((5, 5), bool)):
        flood = np.pad(mask.astype(np.uint8), 1)
        cv2.floodFill(flood, None, (0, 0), 1)
        lamina = (mask | (flood[1:-1, 1:-1] == 0)).astype(np.uint8)
        assert np.array_equal(lamina_extent(mask), lamina) and lamina_extent(mask).dtype == np.uint8
        dist = cv2.distanceTransform(np.pad(lamina, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        assert lamina_edge_distance_px(mask).tobytes() == dist.tobytes()


def test_inlier_counts_in_blocks_are_the_one_product() -> None:
    rng = np.random.default_rng(4)
    pts = rng.normal(0, 0.2, (4000, 3)) + np.array([0, 0, 0.6])
    normals = rng.normal(size=(203, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    offsets = np.einsum("ij,ij->i", pts[rng.integers(0, 4000, 203)], normals)
    expected = (np.abs(pts @ normals.T - offsets) < 0.006).sum(axis=0)
    assert np.array_equal(_inlier_counts(pts, normals, offsets, 0.006), expected)
    assert np.array_equal(_inlier_counts(pts, normals, offsets, 0.006, block=1), expected)


def test_ransac_triples_are_distinct_and_uniform() -> None:
    """The vectorised sampler: three different indices per row, each ordered triple equally likely
    (n = 5: 60 triples, 60 000 rows, every count within 5 standard deviations of 1000)."""
    rows = _distinct_triples(np.random.default_rng(7), 5, 60_000)
    assert rows.min() >= 0 and rows.max() <= 4
    assert np.all((rows[:, 0] != rows[:, 1]) & (rows[:, 0] != rows[:, 2]) & (rows[:, 1] != rows[:, 2]))
    _, counts = np.unique(rows[:, 0] * 25 + rows[:, 1] * 5 + rows[:, 2], return_counts=True)
    assert len(counts) == 60
    assert np.all(np.abs(counts - 1000) < 5 * np.sqrt(1000))


def _reference_corridor(point_m: np.ndarray, down_cam: np.ndarray, depth_m: np.ndarray, labels: np.ndarray,
                        leaf_id: int, rule: CorridorRule, only: np.ndarray | None = None) -> CorridorCheck:
    down = np.asarray(down_cam, np.float64) / np.linalg.norm(down_cam)
    p = np.asarray(point_m, np.float64)
    axis = np.array([p - down * t for t in np.linspace(0.0, rule.height_m, 9)])
    axis = axis[axis[:, 2] > 0.02]
    uv = _project(axis, CAL)
    r_px = rule.radius_m * CAL.fx / float(axis[:, 2].min())
    h, w = depth_m.shape
    x0, x1 = int(max(0, np.floor(uv[:, 0].min() - r_px))), int(min(w, np.ceil(uv[:, 0].max() + r_px) + 1))
    y0, y1 = int(max(0, np.floor(uv[:, 1].min() - r_px))), int(min(h, np.ceil(uv[:, 1].max() + r_px) + 1))
    z = depth_m[y0:y1, x0:x1].astype(np.float64)
    known = np.isfinite(z) & (z > 0)
    if only is not None:
        known &= only[y0:y1, x0:x1]
    vv, uu = np.nonzero(known)
    zk = z[vv, uu]
    d = np.stack([(uu + x0 - CAL.cx) * zk / CAL.fx, (vv + y0 - CAL.cy) * zk / CAL.fy, zk], axis=1) - p
    above = -(d @ down)
    keep = (above > min(rule.other_margin_m, rule.own_margin_m)) & (above <= rule.height_m)
    d, above, zk, vv, uu = d[keep], above[keep], zk[keep], vv[keep], uu[keep]
    radial2 = np.einsum("ij,ij->i", d, d) - above * above
    own = labels[y0:y1, x0:x1][vv, uu] == leaf_id
    hit = (radial2 <= rule.radius_m ** 2) & (above > np.where(own, rule.own_margin_m, rule.other_margin_m))
    if not hit.any():
        return CorridorCheck(0.0, 0.0)
    return CorridorCheck(float(np.sum((zk[hit] * 1000.0 / CAL.fx) ** 2)), float(above[hit].max()))


def test_the_corridor_check_is_the_gather_everything_version() -> None:
    rng = np.random.default_rng(5)
    depth, labels = _blobby_leaf(rng)
    stem = np.zeros(depth.shape, bool)
    stem[236:244, 150:330] = True
    depth[stem] -= 0.02
    rule = CorridorRule(radius_m=0.015, height_m=0.15, other_margin_m=0.005, own_margin_m=0.012, max_blocked_mm2=14)
    stem_rule = CorridorRule(0.012, 0.15, -0.012, 0.0, 0.0)
    blocked = 0
    for _ in range(40):
        u, v = int(rng.integers(180, 460)), int(rng.integers(140, 340))
        z = float(np.nan_to_num(depth[v, u], nan=0.4))
        point = np.array([(u - CAL.cx) * z / CAL.fx, (v - CAL.cy) * z / CAL.fy, z])
        down = np.array([rng.normal(0, 0.08), rng.normal(0, 0.08), 1.0])
        got = check_corridor(point, down, depth, labels, 1, CAL, rule)
        assert got == _reference_corridor(point, down, depth, labels, 1, rule)
        assert check_corridor(point, down, depth, labels, -1, CAL, stem_rule, only=stem) == \
            _reference_corridor(point, down, depth, labels, -1, stem_rule, only=stem)
        blocked += got.blocked(rule)
    assert 0 < blocked < 40  # the draws both block and clear


def test_one_descent_shared_by_a_points_checks_gives_each_checks_own_result() -> None:
    """validate_point's four checks share one Descent (the widest box's height band and stem
    pixels, sliced per check): each must measure what it measures alone, and what the plain
    gather-everything version measures."""
    rng = np.random.default_rng(8)
    depth, labels = _blobby_leaf(rng)
    stem = np.zeros(depth.shape, bool)
    stem[236:244, 150:330] = True
    stem[150:330, 300:304] = True
    depth[stem] -= 0.02
    corridor = CorridorRule(radius_m=0.015, height_m=0.15, other_margin_m=0.005, own_margin_m=0.012,
                            max_blocked_mm2=14)
    fingers = FingerRule(half_opening_m=0.015, thickness_m=0.004, half_width_m=0.005, error_m=0.002,
                         margin_m=0.005, height_m=0.15, max_blocked_mm2=9.0)
    stem_fingers = FingerRule(0.015, 0.004, 0.005, 0.002, -0.005, 0.15, 0.0)
    stems = CorridorRule(0.012, 0.15, -0.012, 0.0, 0.0)
    seen = {"corridor": 0, "fingers": 0, "stem fingers": 0, "stems": 0}
    for k in range(60):
        u, v = int(rng.integers(180, 460)), int(rng.integers(140, 340))
        z = float(np.nan_to_num(depth[v, u], nan=0.4))
        point = np.array([(u - CAL.cx) * z / CAL.fx, (v - CAL.cy) * z / CAL.fy, z])
        down = np.array([rng.normal(0, 0.08), rng.normal(0, 0.08), 1.0])
        closing = closing_axis(down, float(rng.uniform(-np.pi, np.pi)))
        line = Descent(point, down, depth, CAL, 0.15)
        if k % 3:  # reserved as validate_point does (every third not: each check cuts its own box)
            line.reserve(max(corridor.radius_m, fingers.reach_m), 0.005)
        shared = {
            "corridor": check_corridor(point, down, depth, labels, 1, CAL, corridor, descent=line),
            "fingers": check_fingers(point, down, closing, depth, labels, 1, CAL, fingers, descent=line),
            "stem fingers": check_fingers(point, down, closing, depth, labels, -1, CAL, stem_fingers, only=stem,
                                          descent=line),
            "stems": check_corridor(point, down, depth, labels, -1, CAL, stems, only=stem, descent=line),
        }
        alone = {
            "corridor": check_corridor(point, down, depth, labels, 1, CAL, corridor),
            "fingers": check_fingers(point, down, closing, depth, labels, 1, CAL, fingers),
            "stem fingers": check_fingers(point, down, closing, depth, labels, -1, CAL, stem_fingers, only=stem),
            "stems": check_corridor(point, down, depth, labels, -1, CAL, stems, only=stem),
        }
        assert shared == alone
        assert shared["corridor"] == _reference_corridor(point, down, depth, labels, 1, corridor)
        assert shared["stems"] == _reference_corridor(point, down, depth, labels, -1, stems, only=stem)
        for name, check in shared.items():
            seen[name] += check.blocked_mm2 > 0
    assert all(0 < n < 60 for n in seen.values()), seen  # every check both finds something and not


def _plain_band(z_box: np.ndarray, x0: int, y0: int, p: np.ndarray, down: np.ndarray, lo: float,
                hi: float) -> np.ndarray:
    """The corridor's height band as it was computed: the exact heights over the whole box."""
    zb = z_box.astype(np.float64)
    above = (((np.arange(x0, x0 + zb.shape[1]) - CAL.cx)[None, :] * zb / CAL.fx - p[0]) * -down[0]
             - ((np.arange(y0, y0 + zb.shape[0]) - CAL.cy)[:, None] * zb / CAL.fy - p[1]) * down[1]
             - (zb - p[2]) * down[2])
    return (above > lo) & (above <= hi)


def test_the_cheap_height_band_is_the_exact_one_even_at_its_limits() -> None:
    """The band from c - z·g (exact heights only near the limits) against the exact heights
    everywhere: random boxes, limits set exactly on (and one ulp beside) a pixel's height, a
    depth terrace under the camera axis (every pixel at the point's height: ties), no depth."""
    rng = np.random.default_rng(10)
    depth, _ = _blobby_leaf(rng)
    terrace = np.round(depth * 200) / 200  # SGBM-like steps of equal depth
    exact_hits = 0
    for k in range(120):
        z_map = terrace if k % 2 else depth
        u, v = int(rng.integers(150, 490)), int(rng.integers(120, 360))
        z = float(np.nan_to_num(z_map[v, u], nan=0.4))
        p = np.array([(u - CAL.cx) * z / CAL.fx, (v - CAL.cy) * z / CAL.fy, z])
        down = np.array([0.0, 0.0, 1.0]) if k % 3 == 0 else np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), 1.0])
        down /= np.linalg.norm(down)
        x0, y0 = u - int(rng.integers(20, 140)), v - int(rng.integers(20, 120))
        z_box = z_map[y0: v + 90, x0: u + 110]
        lo, hi = [-1e-9, 0.005 - 1e-9, -0.012 - 1e-9][k % 3], 0.15 + 1e-9
        if k % 4 == 1:  # a limit exactly on some pixel's height, or one ulp beside it
            heights = _exact_heights(z_box, np.arange(x0, x0 + z_box.shape[1])[None, :],
                                     np.arange(y0, y0 + z_box.shape[0])[:, None], CAL, p, down)
            lo = float(rng.choice(heights[np.isfinite(heights)]))
            lo = [lo, float(np.nextafter(lo, 1.0)), float(np.nextafter(lo, -1.0))][k % 3]
        got = _height_band(z_box, x0, y0, CAL, p, down, lo, hi)
        want = _plain_band(z_box, x0, y0, p, down, lo, hi)
        assert got.dtype == bool and np.array_equal(got, want)
        exact_hits += int(np.count_nonzero(got))
    assert exact_hits > 0
    # A vertical level with some of the box's rays (g <= 0 there): the exact heights everywhere.
    p = np.array([0.0, 0.0, 0.4])
    for down in (np.array([1.0, 0.0, 0.0]), np.array([0.0, -0.9, 0.1]) / np.hypot(0.9, 0.1)):
        z_box = depth[100:300, 200:450]
        got = _height_band(z_box, 200, 100, CAL, p, down, -0.05, 0.15)
        assert np.array_equal(got, _plain_band(z_box, 200, 100, p, down, -0.05, 0.15)) and got.any()
    nothing = np.full((30, 40), np.nan, np.float32)
    assert not _height_band(nothing, 10, 10, CAL, np.array([0.0, 0.0, 0.4]), np.array([0.0, 0.0, 1.0]),
                            -1e-9, 0.15).any()


def test_pareto_front_in_one_broadcast_is_the_per_leaf_loop() -> None:
    """Ties, exact duplicates, NaN objectives and a single leaf: the same front as the loop."""
    from services.grasp.leaf_selection import LeafScore

    def reference(scores: list[LeafScore]) -> list[int]:
        objs = np.array([[s.clutter, s.distance, s.visibility] for s in scores])
        front = []
        for i, s in enumerate(scores):
            dominated = np.any(np.all(objs >= objs[i], axis=1) & np.any(objs > objs[i], axis=1))
            if not dominated:
                front.append(s.leaf.id)
        return sorted(front)

    rng = np.random.default_rng(11)
    leaf = LeafProperties(id=1, pixels=1, valid_depth_pixels=1, centroid_px=(0.0, 0.0), centroid_m=(0.0, 0.0, 0.4),
                          mean_distance_m=0.4, area_cm2=10.0, normal=(0, 0, -1), plane_residual_mm=0.1,
                          occlusion_ratio=0.0, touches_border=False, clearance_px=1.0, extent_px=1.0,
                          axis_angle_rad=0.0, bbox_px=(0, 0, 1, 1))
    sizes = [1, 2, 5, 13, 40]
    for trial in range(60):
        n = sizes[trial % len(sizes)]
        objs = np.round(rng.random((n, 3)) * 4) / 4  # coarse: many ties and duplicates
        if trial % 7 == 3:
            objs[rng.integers(0, n)] = np.nan
        scores = [LeafScore(leaf.model_copy(update={"id": i + 1}), float(o[0]), float(o[1]), float(o[2]), 0.0)
                  for i, o in enumerate(objs)]
        assert pareto_front(scores) == reference(scores)
    assert pareto_front([]) == []


def test_flat_nonzero_is_numpys_on_strided_crops() -> None:
    rng = np.random.default_rng(9)
    image = rng.random((480, 640)) < 0.05
    for crop in (image[100:300, 200:520], image[0:1, :], image[5:5, 3:9], image[:, 639:], image):
        rows, cols = nonzero_2d(crop)
        ref_rows, ref_cols = np.nonzero(crop)
        assert rows.dtype == ref_rows.dtype and np.array_equal(rows, ref_rows) and np.array_equal(cols, ref_cols)


def test_graspable_area_subsamples_before_comparing_labels() -> None:
    rng = np.random.default_rng(6)
    _, labels = _blobby_leaf(rng)

    def reference(leaf: LeafProperties, margin_mm: float) -> float:
        x0, y0, x1, y1 = leaf.bbox_px
        crop = labels[y0:y1, x0:x1] == leaf.id
        if not crop.any():
            return 0.0
        step = max(1, int(np.ceil(max(crop.shape) / 160)))
        small = crop[::step, ::step]
        flood = np.pad(small.astype(np.uint8), 1)
        cv2.floodFill(flood, None, (0, 0), 1)
        lamina = (small | (flood[1:-1, 1:-1] == 0)).astype(np.uint8)
        dist_px = cv2.distanceTransform(np.pad(lamina, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        mm_per_px = step * leaf.mean_distance_m * 1000.0 / CAL.fx
        return float(np.count_nonzero(small & (dist_px * mm_per_px >= margin_mm)) * mm_per_px * mm_per_px)

    for leaf_id, bbox in ((1, (170, 130, 471, 351)), (2, (380, 170, 461, 231)), (1, (600, 400, 700, 520)),
                          (1, (300, 200, 310, 205)), (3, (0, 0, 640, 480))):
        leaf = LeafProperties(id=leaf_id, pixels=1, valid_depth_pixels=1, centroid_px=(0.0, 0.0),
                              centroid_m=(0.0, 0.0, 0.4), mean_distance_m=0.4, area_cm2=10.0, normal=(0, 0, -1),
                              plane_residual_mm=0.1, occlusion_ratio=0.0, touches_border=False, clearance_px=1.0,
                              extent_px=1.0, axis_angle_rad=0.0, bbox_px=bbox)
        for margin_mm in (0.0, 4.0, 8.0):
            assert graspable_area_mm2(labels, leaf, CAL, margin_mm) == reference(leaf, margin_mm)


def test_vectorised_hypot_is_numpys_bit_for_bit() -> None:
    # Every pixel offset of a 1440 × 1080 image from its centre, and wide random float32 pairs.
    dx = np.arange(1440, dtype=np.float32)[None, :] - np.float32(719.5)
    dy = np.arange(1080, dtype=np.float32)[:, None] - np.float32(539.5)
    assert _hypot32(dx, dy).tobytes() == np.hypot(dx, dy).tobytes()
    rng = np.random.default_rng(7)
    a = (rng.normal(0, 300, 200_000) * rng.choice([1e-4, 1.0, 30.0], 200_000)).astype(np.float32)
    b = rng.normal(0, 300, 200_000).astype(np.float32)
    assert _hypot32(a, b).tobytes() == np.hypot(a, b).tobytes()
