"""Per-pixel grasp score maps over one leaf (paper §3.3.2–3.3.3), vectorised over the leaf's crop.

Maps (all in [0, 1], 0 off the leaf): flatness F = exp(−α·|∇Z|) on metric depth (metres per
pixel); approach alignment A = share·|ray·v| + (1−share)·|n·v| (erratum: the camera ray alone is
nearly constant for a downward camera, so the local leaf normal against the approach direction v
joins it); edge E = min(1, d_edge_mm / d_ref_mm) with d_ref = d_safe or the leaf's inscribed
radius (`edge_saturation`); accessibility Acc = 0.7·(1 − d(p,c)/d_max) + 0.3·cosθ;
stem = 1 − exp(−α·d_stem_mm); geometric = (w·[F, A, E, Acc] / Σw) · stem. Slopes and normals come
from a local plane fit (`_plane_slopes`), d_edge from the leaf's hole-filled outline.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from services.grasp.config import GraspConfig
from services.grasp.masks import nonzero_2d
from shared.calibration import StereoCalibration

__all__ = ["ScoreMaps", "compute_score_maps", "lamina_extent", "lamina_edge_distance_px"]

MAP_NAMES = ("flatness", "approach_ray", "approach_normal", "edge", "accessibility", "stem", "geometric")


@dataclass
class ScoreMaps:
    """Maps over the crop [y0:y1, x0:x1] of the full image, plus the crop's depth and leaf mask."""

    x0: int
    y0: int
    mask: np.ndarray  # bool (h, w)
    depth_m: np.ndarray  # float32 (h, w), NaN unknown
    maps: dict[str, np.ndarray]  # float32 (h, w) each, MAP_NAMES
    edge_mm: np.ndarray  # float32 (h, w) distance to the leaf's edge in millimetres
    inscribed_radius_mm: float  # edge_mm at the leaf's deepest point (0 for an empty mask)
    median_depth_m: float | None = None  # of the leaf's known depth, NaN when none is known (None: not measured)

    @property
    def geometric(self) -> np.ndarray:
        return self.maps["geometric"]


def _plane_slopes(depth_m: np.ndarray, known: np.ndarray, z_ref_m: float,
                  sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the slopes (dZ/du, dZ/dv in metres per pixel) of the plane fitted to the leaf's
    known depth around it, Gaussian-weighted with `sigma_px`.

    SGBM depth comes in terraces (sub-pixel disparity steps, upsampled from the working scale):
    pixel-wise gradients are 0 on a terrace and large at its step, so the flattest-looking pixel
    would be noise. A weighted least-squares plane over the leaf's own pixels (never the fill
    outside it, which would make every margin look flat) measures the surface the fingers meet.
    The fit is smooth at the scale of sigma, so it runs on a grid `step` times coarser (area
    averages of the weights and weighted depths) and is interpolated back.
    """
    h, w = known.shape
    step = max(1, int(sigma_px // 2.5))
    hs, ws = -(-h // step), -(-w // step)
    m_full = known.astype(np.float32)
    z_full = np.where(known, depth_m - np.float32(z_ref_m), 0.0).astype(np.float32, copy=False) * 1000.0  # mm
    if step > 1:
        m = cv2.resize(m_full, (ws, hs), interpolation=cv2.INTER_AREA).astype(np.float64)
        mz = cv2.resize(z_full, (ws, hs), interpolation=cv2.INTER_AREA).astype(np.float64)
    else:
        m, mz = m_full.astype(np.float64), z_full.astype(np.float64)
    # The coarse pixel offsets as a row and a column, broadcast (each product is per pixel, so the
    # same values as on meshgrids), and m·u, m·v formed once for the moments that share them.
    u = (np.arange(ws, dtype=np.float64) - ws / 2)[None, :]
    v = (np.arange(hs, dtype=np.float64) - hs / 2)[:, None]
    sigma = sigma_px / step

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (0, 0), sigma)

    m_u, m_v = m * u, m * v
    s1 = np.maximum(blur(m), 1e-9)
    mu, mv, mean_z = blur(m_u) / s1, blur(m_v) / s1, blur(mz) / s1
    cuu = blur(m_u * u) / s1 - mu * mu
    cvv = blur(m_v * v) / s1 - mv * mv
    cuv = blur(m_u * v) / s1 - mu * mv
    cuz = blur(mz * u) / s1 - mu * mean_z
    cvz = blur(mz * v) / s1 - mv * mean_z
    det = cuu * cvv - cuv * cuv
    ok = (det > 1e-6) & (s1 > 1e-3)
    det = np.where(ok, det, 1.0)
    # mm per coarse pixel → metres per full-resolution pixel
    slopes = []
    for numerator in (cvv * cuz - cuv * cvz, cuu * cvz - cuv * cuz):
        coarse = (np.where(ok, numerator / det, 0.0) / (1000.0 * step)).astype(np.float32)
        full = cv2.resize(coarse, (ws * step, hs * step), interpolation=cv2.INTER_LINEAR)[:h, :w] if step > 1 \
            else coarse
        slopes.append(full)  # a view (the padded tail cut off): the callers' arithmetic is per pixel
    return slopes[0], slopes[1]


@lru_cache(maxsize=4)
def _camera_terms(shape: tuple[int, int], width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                  centre_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of an image of `shape`, what depends on the camera alone: the length of the pixel's
    ray (z = 1) and the accessibility term. Computed once per camera (12 MB at 1440×1080, read-only)
    and cropped per leaf: the same arithmetic per pixel as on the crop, so the same values."""
    h, w = shape
    rx = ((np.arange(w, dtype=np.float32) - cx) / fx)[None, :]
    ry = ((np.arange(h, dtype=np.float32) - cy) / fy)[:, None]
    ray_norm = np.sqrt(rx * rx + ry * ry + 1.0)
    centre = np.array([(width - 1) / 2, (height - 1) / 2], np.float32)
    d_max = float(np.hypot(*centre))
    d_centre = _hypot32(np.arange(w, dtype=np.float32)[None, :] - centre[0],
                        np.arange(h, dtype=np.float32)[:, None] - centre[1])
    cos_theta = 1.0 / ray_norm  # angle between the ray to p and the optical (forward) axis
    accessibility = centre_share * (1.0 - d_centre / d_max) + (1.0 - centre_share) * cos_theta
    ray_norm.flags.writeable = accessibility.flags.writeable = False
    return ray_norm, accessibility


def _hypot32(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """float32 √(x² + y²), broadcast: the squares summed and rooted in float64 and rounded once,
    which is how glibc's hypotf computes np.hypot for float32 (the same bits:
    tests/unit/test_grasp_fast_paths.py), vectorised instead of one libm call per pixel (5x)."""
    x64, y64 = np.asarray(x, np.float64), np.asarray(y, np.float64)
    out: np.ndarray = np.sqrt(x64 * x64 + y64 * y64).astype(np.float32)
    return out


def lamina_extent(mask: np.ndarray) -> np.ndarray:
    """uint8 mask of the lamina the edge distance measures to: the leaf with its holes filled.

    A hole inside a segmented leaf (a stereo hole, a specular spot, a small leaf lying on it) is
    not the leaf's margin, where tissue tears: measured to it, the deepest point of the leaf moves
    off the midrib. What lies on top is the approach-corridor check's business.
    """
    return _padded_lamina(mask)[1:-1, 1:-1].copy()


def _padded_lamina(mask: np.ndarray) -> np.ndarray:
    """`lamina_extent` with a one-pixel zero border (what the edge distance transform needs)."""
    # A bool mask is read as the uint8 0/1 that astype would copy it to (a view: no pass over it).
    src = np.ascontiguousarray(mask).view(np.uint8) if mask.dtype == np.bool_ else mask.astype(np.uint8)
    flood = cv2.copyMakeBorder(src, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    # Marks the background reached from outside 2; the leaf stays 1 and its holes 0.
    cv2.floodFill(flood, None, (0, 0), 2)
    return np.not_equal(flood, 2).view(np.uint8)


def lamina_edge_distance_px(mask: np.ndarray) -> np.ndarray:
    """float32, per pixel of `mask`, the distance (pixels) to the outside of its lamina (0 off it)."""
    dist: np.ndarray = cv2.distanceTransform(_padded_lamina(mask), cv2.DIST_L2, 5)[1:-1, 1:-1]
    return dist


def _edge_reference_mm(inscribed_radius_mm: float, config: GraspConfig) -> float:
    """The d_edge at which E saturates: d_safe, or (inward) the leaf's own inscribed radius when larger.

    With a fixed d_safe every point deeper than d_safe scores E = 1, so the other terms (chiefly
    accessibility, which pulls toward the image centre) place the point anywhere on that plateau.
    Saturating at the inscribed radius keeps the paper's E = min(1, d_edge/d_safe) near the edge
    and makes the deepest point of the leaf — on the midrib where the lamina is widest — E's peak.
    """
    if config.edge_saturation == "d_safe":
        return config.edge_safe_mm
    return max(config.edge_safe_mm, inscribed_radius_mm)


def compute_score_maps(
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
    dz_du, dz_dv = _plane_slopes(depth, known, z_leaf, sigma_px)  # metres of depth per pixel
    # F as the paper writes it: exp(-5·|grad D|) with D the metric depth map (metres, per pixel).
    # On smooth lamina that is ≈ 1 (a 20° slope at 0.27 mm per pixel: 0.9995); it falls where the
    # surface steps. Tilt itself is scored by the approach term's leaf normal (erratum).
    # Each formula below is written as in-place steps in its own order of operations (the same
    # bits as the one-line expression; fewer crop-sized temporaries).
    flatness = dz_du * dz_du
    flatness += dz_dv * dz_dv
    np.sqrt(flatness, out=flatness)
    flatness *= -config.flatness_alpha
    np.exp(flatness, out=flatness)
    z_safe = np.maximum(z, 1e-3)
    fy_over_z = None if calib.fy == calib.fx else calib.fy / z_safe
    fx_over_z = np.divide(calib.fx, z_safe, out=z_safe)
    gx = dz_du * fx_over_z  # dZ/dX, metres per metre: the surface normal's slope
    gy = dz_dv * (fx_over_z if fy_over_z is None else fy_over_z)
    v = np.asarray(approach_cam, np.float32)
    v = v / np.linalg.norm(v)
    # The crop's rays and pixel offsets as a row (u) and a column (v), broadcast to the crop.
    rx = ((np.arange(x0, x1, dtype=np.float32) - calib.cx) / calib.fx)[None, :]
    ry = ((np.arange(y0, y1, dtype=np.float32) - calib.cy) / calib.fy)[:, None]
    ray_norm_img, accessibility_img = _camera_terms(labels.shape, calib.width, calib.height, calib.fx, calib.fy,
                                                    calib.cx, calib.cy, config.accessibility_centre_share)
    ray_norm = ray_norm_img[y0:y1, x0:x1]
    approach_ray = rx * v[0] + ry * v[1]
    approach_ray += v[2]
    np.abs(approach_ray, out=approach_ray)
    approach_ray /= ray_norm
    # |n·v| with n ∝ (dZ/dX, dZ/dY, −1), the local normal facing the camera
    approach_normal = gx * v[0]
    approach_normal += gy * v[1]
    approach_normal -= v[2]
    np.abs(approach_normal, out=approach_normal)
    normal_len = gx * gx
    normal_len += gy * gy
    normal_len += 1.0
    np.sqrt(normal_len, out=normal_len)
    approach_normal /= normal_len
    edge_px = lamina_edge_distance_px(mask)
    edge_mm = edge_px * z_per_fx
    edge_mm *= 1000.0
    # The largest on the leaf, without gathering the leaf's pixels first (the same maximum).
    inscribed_radius_mm = float(np.max(edge_mm, where=mask, initial=-np.inf)) if mask.any() else 0.0
    # min(1, ·) as a clip: the same values (no NaN here), at a third of np.minimum's cost.
    edge = edge_mm / _edge_reference_mm(inscribed_radius_mm, config)
    np.clip(edge, -np.inf, 1.0, out=edge)
    # A map of its own, clipped as it is copied out of the cached image (copy-then-clip's values).
    accessibility = np.clip(accessibility_img[y0:y1, x0:x1], 0.0, 1.0)
    stem_crop = stem_mask[y0:y1, x0:x1]
    if stem_crop.any():
        d_stem_px = cv2.distanceTransform(np.logical_not(stem_crop).view(np.uint8), cv2.DIST_L2, 5)
    else:
        # No stem in the crop: measure to the nearest stem pixel anywhere (or treat it as far away).
        d_stem_px = np.full(mask.shape, 1e4, np.float32)
        if stem_mask.any():
            sy, sx = nonzero_2d(stem_mask[:: 4, :: 4])
            pts = np.stack([sx * 4, sy * 4], axis=1).astype(np.float32)
            cy_, cx_ = (y0 + y1) / 2, (x0 + x1) / 2
            nearest = pts[np.argmin(np.hypot(pts[:, 0] - cx_, pts[:, 1] - cy_))]
            d_stem_px = _hypot32(np.arange(x0, x1, dtype=np.float32)[None, :] - nearest[0],
                                 np.arange(y0, y1, dtype=np.float32)[:, None] - nearest[1])
    stem = d_stem_px * z_per_fx  # d_stem_mm, then the stem term in place
    stem *= 1000.0
    stem *= -config.stem_alpha_per_mm
    np.exp(stem, out=stem)
    np.subtract(1.0, stem, out=stem)
    w = config.grasp_weights
    a_share = config.approach_ray_share
    approach = approach_ray * a_share
    approach += approach_normal * (1.0 - a_share)
    weighted = [(w.flatness, "flatness", flatness), (w.approach, "approach", approach), (w.edge, "edge", edge),
                (w.accessibility, "accessibility", accessibility)]
    active = [(weight, term_map) for weight, name, term_map in weighted if config.uses(name) and weight > 0]
    # Divided by the active weights' sum so S_CV stays in [0, 1] whatever the weights (the paper's sum
    # to 1); clipping instead would flatten every pixel above 1 into one plateau.
    weight_sum = sum(weight for weight, _ in active)
    geometric = np.zeros_like(edge)
    for weight, term_map in active:
        geometric += weight * term_map
    geometric /= max(weight_sum, 1e-9)
    geometric *= stem if config.uses("stem") else 1.0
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
    # edge_mm is float32 already and nothing writes to it: returned as it is, not copied.
    return ScoreMaps(x0, y0, mask, depth, maps, edge_mm.astype(np.float32, copy=False), inscribed_radius_mm,
                     median_m)
