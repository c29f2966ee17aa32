"""Depth completion on segmented leaves: each leaf's stereo holes filled from a robust fit of its
own measured surface, only where that fit is supported, with a mask of what was filled.

Stereo leaves a leaf's pixels without depth where the right camera cannot see them (the left
band, x < disparity) and where SGBM's uniqueness and speckle filters drop textureless lamina. A
leaf is a smooth sheet: where enough of it is measured, its surface there predicts the rest. The
fit is in inverse depth over normalised image coordinates (x/z, y/z), where a plane in camera
coordinates is exactly affine (1/z = a·x' + b·y' + c) and a gently curved lamina is close to a
quadratic; residuals are weighted by z² so the Huber loss and the residual bound are in depth
millimetres. A leaf is filled only when its measured pixels are many and spread out enough, the
fit explains them (inlier share, RMS residual), and then only at its pixels inside the convex
hull of the measured pixels it explains or within `max_extrapolation_mm` of one, and nearer to
one of those than to a measured pixel it does not explain (a second leaf merged into the mask).

Filled pixels are marked (`FillResult.filled`, carried as ``LeafScene.extras["depth_filled"]``)
so the grasp planner can tell measured depth from predicted depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, Field

from shared.calibration import StereoCalibration
from shared.scene import DEPTH_FILLED

__all__ = ["LeafDepthFillConfig", "FillResult", "LeafFit", "fit_surfaces", "fill_leaf_depth", "FILLED_MASK_KEY"]

FILLED_MASK_KEY = DEPTH_FILLED  # LeafScene.extras key: bool (H, W), True where depth was filled


class LeafDepthFillConfig(BaseModel):
    """Chosen on the perception-tuning scenes 25000–25005 of the compound, crowded and tilted_nopose
    levels (never a benchmark seed): against reach 25 mm, 10 mm filled 0.3–0.4 points less of the
    leaf pixels within 1 cm and 50 mm at most 0.1 more; plane-only 0.1–0.6 less; a 1.5 mm residual
    bound or a 0.95 inlier share no better. On the leaf's own pixels < 0.05 % of the fill is off by
    more than 1 cm; what misses lies on another leaf merged into the instance by segmentation.

    Off by default: it lifts leaf pixels within 1 cm of all from 0.78–0.82 to 0.80–0.84 on the
    benchmark levels (target 0.90: most of what is missing has no instance at all), changed no
    validation twin's outcome in geometric mode, and costs ~9 ms of perception, 1.5 MB on the wire and
    a change of the CNN's patches (trained on unfilled depth) that nobody has measured yet."""

    enabled: bool = False
    model: str = Field("auto", pattern="^(plane|quadratic|auto)$",
                       description="surface model: auto takes the quadratic only where it fits clearly better")
    min_known_px: int = Field(40, ge=6, description="measured pixels a leaf needs, at the fit's working scale")
    min_spread_mm: float = Field(4.0, ge=0, description="std of the measured pixels along their minor axis")
    quadratic_min_spread_mm: float = Field(8.0, ge=0, description="minor-axis std the quadratic needs")
    quadratic_gain: float = Field(0.75, gt=0, le=1.0,
                                  description="auto: quadratic when its RMS is below this share of the plane's")
    plane_good_mm: float = Field(1.0, ge=0, description="auto: a plane this close needs no quadratic")
    min_unknown_px: int = Field(10, ge=1, description="a leaf with fewer holes (working scale) is left as it is")
    huber_mm: float = Field(1.5, gt=0, description="Huber loss scale of the robust fit (depth mm)")
    inlier_mm: float = Field(4.0, gt=0, description="a measured pixel this close to the fit is an inlier")
    min_inlier_share: float = Field(0.85, ge=0, le=1.0)
    max_residual_mm: float = Field(2.5, gt=0, description="RMS depth residual of the inliers")
    max_extrapolation_mm: float = Field(25.0, ge=0,
                                        description="fill this far outside the measured pixels' convex hull")
    max_fit_points: int = Field(200, ge=10)
    irls_iterations: int = Field(4, ge=1)


@dataclass(frozen=True)
class LeafFit:
    """One leaf's surface: 1/z = coef · (1, x', y'[, x'², x'y', y'²]) with x' = (u−cx)/fx."""

    coef: np.ndarray  # (6,) float64, quadratic terms 0 for a plane
    model: str  # "plane" or "quadratic"
    rms_mm: float  # RMS depth residual of the inliers
    inlier_share: float


@dataclass
class FillResult:
    depth_m: np.ndarray  # float32 (H, W): the input depth with the filled pixels set
    filled: np.ndarray  # bool (H, W): pixels whose depth is predicted, not measured
    fits: dict[int, LeafFit]  # leaves whose holes were filled (where trusted)
    refused: dict[int, str]  # leaf id -> why its holes were left unknown


def _features(xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """(..., 6) quadratic features of normalised image coordinates; a plane uses the first 3."""
    return np.stack([np.ones_like(xn), xn, yn, xn * xn, xn * yn, yn * yn], axis=-1)


def fit_surfaces(xn: np.ndarray, yn: np.ndarray, z_m: np.ndarray, valid: np.ndarray, k: int,
                 config: LeafDepthFillConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust fits of L leaves at once: 1/z on the first `k` features (3 plane, 6 quadratic).

    Inputs are (L, P) point sets padded to P (`valid` marks real points). Huber IRLS with the
    residual in depth mm (z²·Δ(1/z)). Returns the (L, 6) coefficients (unused terms 0), the
    inlier share and the inliers' RMS residual in mm, each (L,).
    """
    inv_z = np.where(valid, 1.0 / np.where(valid, z_m, 1.0), 0.0)
    scale = np.where(valid, 1000.0 * z_m * z_m, 0.0)
    a = _features(xn, yn)[..., :k] * scale[..., None]  # (L, P, k): rows in mm per unit of 1/z
    b = inv_z * scale
    # Start from the level plane at the median depth: a least-squares start would be dragged across
    # a merged second surface, and a few Huber steps from there do not get back to the majority.
    z_med = np.nanmedian(np.where(valid, z_m, np.nan), axis=1)
    r0 = np.abs(z_m - z_med[:, None]) * 1000.0
    weights = np.where(valid, np.where(r0 <= config.huber_mm, 1.0, config.huber_mm / np.maximum(r0, 1e-12)), 0.0)
    ridge = 1e-9 * np.eye(k)  # keeps a degenerate set solvable; the spread test refuses those
    coef = np.zeros((len(a), k))
    for _ in range(config.irls_iterations):
        aw = a * weights[..., None]
        awt = aw.transpose(0, 2, 1)
        coef = np.linalg.solve(awt @ a + ridge, awt @ b[..., None])[..., 0]
        r = np.abs((a @ coef[..., None])[..., 0] - b)
        weights = np.where(valid, np.where(r <= config.huber_mm, 1.0, config.huber_mm / np.maximum(r, 1e-12)), 0.0)
    # Huber still pulls by its scale toward every gross outlier (a merged second leaf): refit on the
    # inliers alone, least squares, so what is filled is the surface they lie on.
    r = np.abs((a @ coef[..., None])[..., 0] - b)
    aw = a * (valid & (r <= config.inlier_mm))[..., None]
    awt = aw.transpose(0, 2, 1)
    coef = np.linalg.solve(awt @ a + ridge, awt @ b[..., None])[..., 0]
    r = np.abs((a @ coef[..., None])[..., 0] - b)
    inliers = valid & (r <= config.inlier_mm)
    n_valid = np.maximum(valid.sum(axis=1), 1)
    n_in = inliers.sum(axis=1)
    share = n_in / n_valid
    rms = np.sqrt(np.where(inliers, r * r, 0.0).sum(axis=1) / np.maximum(n_in, 1))
    rms = np.where(n_in > 0, rms, np.inf)
    full = np.zeros((len(a), 6))
    full[:, :k] = coef
    return full, share, rms


def _bounding_boxes(labels: np.ndarray, n: int) -> np.ndarray:
    """(n+1, 4) x0, y0, x1, y1 (exclusive) of every label; absent labels get an empty box.

    One stable sort of the labelled pixels (a radix sort for uint16) and segment reductions:
    several times faster than `np.minimum.at` on a leafy image."""
    box = np.zeros((n + 1, 4), np.int64)
    flat = np.flatnonzero(labels)
    if flat.size == 0:
        return box
    lab = labels.ravel()[flat]
    order = np.argsort(lab, kind="stable")
    lab, flat = lab[order], flat[order]
    ys, xs = np.divmod(flat, labels.shape[1])
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ids = lab[starts].astype(np.int64)
    # Within a label the pixels stay in raster order: the rows' min and max are the first and last.
    box[ids, 1] = ys[starts]
    box[ids, 3] = ys[np.r_[starts[1:], len(ys)] - 1] + 1
    box[ids, 0] = np.minimum.reduceat(xs, starts)
    box[ids, 2] = np.maximum.reduceat(xs, starts) + 1
    return box


def _trusted_region(inliers: np.ndarray, outliers: np.ndarray, mm_per_px: float, reach_mm: float) -> np.ndarray:
    """Pixels of the crop the fit may fill: inside the convex hull of the pixels it explains
    (`inliers`) or within `reach_mm` of one, and nearer to one of them than to a measured pixel
    it does not explain (`outliers`: another surface, e.g. a second leaf merged into the mask)."""
    # The hull of each row's outermost inliers is the hull of them all, from far fewer points.
    rows = np.flatnonzero(inliers.any(axis=1))
    first = inliers[rows].argmax(axis=1)
    last = inliers.shape[1] - 1 - inliers[rows, ::-1].argmax(axis=1)
    ends = np.concatenate([np.stack([first, rows], axis=1), np.stack([last, rows], axis=1)]).astype(np.int32)
    hull = np.zeros(inliers.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(ends), 1)
    trusted = hull.astype(bool)
    d_in = cv2.distanceTransform((~inliers).astype(np.uint8), cv2.DIST_L2, 5)
    if reach_mm > 0:
        trusted |= d_in * mm_per_px <= reach_mm
    if outliers.any():
        trusted &= d_in < cv2.distanceTransform((~outliers).astype(np.uint8), cv2.DIST_L2, 5)
    return trusted


def _blocks(full: int, work: int) -> tuple[np.ndarray, np.ndarray]:
    """For each working-scale index, the first full-resolution index that maps to it (nearest,
    floor(i·work/full)) and how many do."""
    owner = np.arange(full) * work // full
    first = np.searchsorted(owner, np.arange(work))
    count = np.diff(np.r_[first, full])
    return first, count


def fill_leaf_depth(
    depth_m: np.ndarray,
    labels: np.ndarray,
    calib: StereoCalibration,
    config: LeafDepthFillConfig | None = None,
    *,
    work_labels: np.ndarray | None = None,
    work_depth_m: np.ndarray | None = None,
    work_scale: float = 1.0,
    boxes_px: dict[int, tuple[int, int, int, int]] | None = None,
    in_place: bool = False,
) -> FillResult:
    """Fill every leaf's unknown depth (full-resolution `depth_m` in metres, NaN unknown; `labels`
    uint16) where its fit is trustworthy. Fits and trust regions are computed on `work_labels` /
    `work_depth_m` at `work_scale` when given (the segmenter's working scale) and evaluated at
    every full-resolution pixel they cover. `boxes_px` (leaf id → full-resolution x0, y0, x1, y1,
    exclusive; e.g. `LeafProperties.bbox_px`) spares finding the leaves' boxes; leaves without
    one are not filled. `in_place` writes the fill into `depth_m` itself."""
    config = config or LeafDepthFillConfig()
    h, w = labels.shape
    filled = np.zeros((h, w), bool)
    n = int(labels.max()) if labels.size else 0
    if n == 0 or not config.enabled:
        return FillResult(depth_m, filled, {}, {})
    if work_labels is None or work_depth_m is None:
        work_labels, work_depth_m, work_scale = labels, depth_m, 1.0
    wc = calib.scaled(work_scale) if work_scale != 1.0 else calib
    finite = np.isfinite(work_depth_m)
    counts = np.bincount(work_labels.ravel(), minlength=n + 1)
    known_counts = np.bincount((work_labels * finite).ravel(), minlength=n + 1)  # label 0 gets the rest
    holes = counts - known_counts
    refused: dict[int, str] = {}
    wanted = [i for i in range(1, n + 1) if holes[i] >= config.min_unknown_px
              and (boxes_px is None or i in boxes_px)]
    for i in wanted:
        if known_counts[i] < config.min_known_px:
            refused[i] = f"{known_counts[i]} measured pixels"
    wanted = [i for i in wanted if i not in refused]
    if not wanted:
        return FillResult(depth_m, filled, {}, refused)
    rh, rw = work_labels.shape
    if boxes_px is None:
        boxes = _bounding_boxes(work_labels, n)
    else:  # the leaves' full-resolution boxes at the working scale, a pixel wider (rounding)
        boxes = np.zeros((n + 1, 4), np.int64)
        for leaf_id, (bx0, by0, bx1, by1) in boxes_px.items():
            boxes[leaf_id] = (max(0, bx0 * rw // w - 1), max(0, by0 * rh // h - 1),
                              min(rw, (bx1 - 1) * rw // w + 2), min(rh, (by1 - 1) * rh // h + 2))
    p = config.max_fit_points
    pts = np.zeros((len(wanted), 3, p))  # x', y', z per sampled point
    valid = np.zeros((len(wanted), p), bool)
    crops: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # x0, y0, mask, known
    for row, leaf_id in enumerate(wanted):
        x0, y0, x1, y1 = (int(v) for v in boxes[leaf_id])
        mask = work_labels[y0:y1, x0:x1] == leaf_id
        known = mask & finite[y0:y1, x0:x1]
        flat = np.flatnonzero(known)  # flatnonzero + divmod: far faster than nonzero on 2D
        if len(flat) > p:  # an even spread over the raster order: deterministic, and no permutation to draw
            flat = flat[np.linspace(0, len(flat) - 1, p).astype(np.int64)]
        ys, xs = np.divmod(flat, known.shape[1])
        m = len(flat)
        pts[row, 0, :m] = (xs + x0 - wc.cx) / wc.fx
        pts[row, 1, :m] = (ys + y0 - wc.cy) / wc.fy
        pts[row, 2, :m] = work_depth_m[y0:y1, x0:x1].ravel()[flat]
        valid[row, :m] = True
        crops.append((x0, y0, mask, known))
    xn, yn, z = pts[:, 0], pts[:, 1], pts[:, 2]
    # Spread of the measured points on the leaf, in mm: a strip cannot pin down a tilt across it.
    nv = valid.sum(axis=1)
    z_med = np.nanmedian(np.where(valid, z, np.nan), axis=1)
    mx, my = (xn * valid).sum(axis=1) / nv, (yn * valid).sum(axis=1) / nv
    dx, dy = np.where(valid, xn - mx[:, None], 0.0), np.where(valid, yn - my[:, None], 0.0)
    cxx, cyy, cxy = (dx * dx).sum(axis=1) / nv, (dy * dy).sum(axis=1) / nv, (dx * dy).sum(axis=1) / nv
    minor = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
    minor_mm = np.sqrt(np.maximum(minor, 0.0)) * z_med * 1000.0
    coef, share, rms = fit_surfaces(xn, yn, z, valid, 3, config)
    model = np.array(["plane"] * len(wanted), dtype=object)
    if config.model != "plane":
        plane_ok = (rms <= config.plane_good_mm) & (share >= config.min_inlier_share)
        try_q = (minor_mm >= config.quadratic_min_spread_mm) & (config.model == "quadratic" or ~plane_ok)
        if try_q.any():
            q_coef, q_share, q_rms = fit_surfaces(xn[try_q], yn[try_q], z[try_q], valid[try_q], 6, config)
            better = np.ones(len(q_rms), bool) if config.model == "quadratic" else (
                (q_rms < config.quadratic_gain * rms[try_q]) & (q_share >= share[try_q]))
            rows = np.flatnonzero(try_q)[better]
            coef[rows], share[rows], rms[rows] = q_coef[better], q_share[better], q_rms[better]
            model[rows] = "quadratic"
    region = np.zeros(work_labels.shape, np.uint16)  # leaf id where that leaf may be filled
    coefs = np.zeros((n + 1, 6))
    z_bounds = np.zeros((n + 1, 2))
    fits: dict[int, LeafFit] = {}
    slack = max(config.max_extrapolation_mm, config.inlier_mm) / 1000.0
    for row, leaf_id in enumerate(wanted):
        if minor_mm[row] < config.min_spread_mm:
            refused[leaf_id] = f"measured pixels spread {minor_mm[row]:.1f} mm"
            continue
        if share[row] < config.min_inlier_share:
            refused[leaf_id] = f"{model[row]} fit explains {share[row]:.0%} of the measured pixels"
            continue
        if rms[row] > config.max_residual_mm:
            refused[leaf_id] = f"{model[row]} fit residual {rms[row]:.1f} mm"
            continue
        x0, y0, mask, known = crops[row]
        # Every measured pixel of the leaf against the fit: the ones it does not explain bound the fill.
        kf = np.flatnonzero(known)
        ky, kx = np.divmod(kf, known.shape[1])
        zk = work_depth_m[y0 : y0 + known.shape[0], x0 : x0 + known.shape[1]].ravel()[kf].astype(np.float64)
        model_inv = _features((kx + x0 - wc.cx) / wc.fx, (ky + y0 - wc.cy) / wc.fy) @ coef[row]
        explained = np.abs(model_inv - 1.0 / zk) * 1000.0 * zk * zk <= config.inlier_mm
        inliers = np.zeros(known.shape, bool)
        outliers = np.zeros(known.shape, bool)
        inliers.ravel()[kf[explained]] = True
        outliers.ravel()[kf[~explained]] = True
        trusted = _trusted_region(inliers, outliers, z_med[row] * 1000.0 / wc.fx, config.max_extrapolation_mm)
        region[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]][mask & trusted] = leaf_id
        coefs[leaf_id] = coef[row]
        zs = z[row, : nv[row]]
        # A fill beyond the measured depths by more than the extrapolation reach is not this leaf's surface.
        z_bounds[leaf_id] = (float(zs.min()) - slack, float(zs.max()) + slack)
        fits[leaf_id] = LeafFit(coef[row].copy(), str(model[row]), float(rms[row]), float(share[row]))
    if not fits:
        return FillResult(depth_m, filled, fits, refused)
    # The full-resolution pixels to fill: unknown, on a leaf, inside that leaf's trusted region.
    # Found from the working scale (the labels were upscaled from it): every full-resolution pixel
    # of each trusted working pixel at or next to an unknown one, never a whole-image pass.
    near_unknown = cv2.dilate((~finite).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    sy, sx = np.divmod(np.flatnonzero((region > 0) & near_unknown), rw)
    row_first, row_count = _blocks(h, rh)
    col_first, col_count = _blocks(w, rw)
    span = int(max(row_count.max(), col_count.max()))
    dy, dx = (a.ravel() for a in np.mgrid[0:span, 0:span])
    inside = (dy[None, :] < row_count[sy, None]) & (dx[None, :] < col_count[sx, None])
    ys = (row_first[sy, None] + dy[None, :])[inside]
    xs = (col_first[sx, None] + dx[None, :])[inside]
    owner = np.broadcast_to(region[sy, sx][:, None], inside.shape)[inside]
    keep = (labels[ys, xs] == owner) & np.isnan(depth_m[ys, xs])
    ys, xs = ys[keep], xs[keep]
    if len(ys) == 0:
        return FillResult(depth_m, filled, fits, refused)
    lab = labels[ys, xs].astype(np.int64)
    c = coefs[lab]
    inv_z = (_features((xs - calib.cx) / calib.fx, (ys - calib.cy) / calib.fy) * c).sum(axis=1)
    with np.errstate(divide="ignore"):
        zf = np.where(inv_z > 0, 1.0 / inv_z, np.nan)
    ok = (zf >= z_bounds[lab, 0]) & (zf <= z_bounds[lab, 1])
    out = depth_m if in_place else depth_m.copy()
    out[ys[ok], xs[ok]] = zf[ok].astype(np.float32)
    filled[ys[ok], xs[ok]] = True
    return FillResult(out, filled, fits, refused)
