"""The fingers' descent corridor in 3D, and the gantry's vertical when the camera reports no pose.

The open fingers descend along the gantry's vertical onto the point. What they can hit is what
lies inside the cylinder of the footprint's radius around that vertical line, from a little above
the point up to the approach height: in the image that cylinder is a slanted, perspective-widened
region (a leaf 8 cm above the point and 12 mm to the side projects far from the point's pixel
under a tilted camera), so the check back-projects every pixel the depth map knows in the
cylinder's image bounds and measures it in the gantry frame — segmented or not, inside the target
leaf's mask or not (a merged segment is as solid as a separate one).

Two heights count (`CorridorRule`): anything but the target leaf that stands more than
`other_margin_m` above the point is met before the lamina is in the slot; the target leaf's own
pixels count only above `own_margin_m` (the slot depth: a tilted or curled lamina rises inside the
footprint, and that is the tilt rule's business, but lamina above the slot's top is something the
fingers hit — often another leaf the segmentation merged in).

The fingers themselves reach past that cylinder: they close across the midrib, so each lands
beside the target leaf, 15–19 mm from the point along the closing axis and 5 mm across it — where
a compound leaf's neighbouring leaflets lie. `check_fingers` measures those two boxes (grown by the
positioning error) for any surface but the target's higher than the point: a leaflet there is met
before the lamina is in the slot. A 19 mm cylinder would also block the clear space across the
closing axis; the boxes do not.

Without a camera pose the vertical is estimated from the ground the plant stands on: the plane of
the far background (soil, tray, bench) fitted with RANSAC to the unlabelled depth. When that fails
the camera axis stands in, and the planner widens its margins (`VerticalEstimate.source`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.grasp.masks import nonzero_2d
from shared.calibration import StereoCalibration

__all__ = ["CorridorRule", "CorridorCheck", "Descent", "FingerRule", "VerticalEstimate", "check_corridor",
           "check_fingers", "closing_axis", "estimate_vertical", "finger_low_m", "slot_tilt_deg"]

VerticalSource = Literal["pose", "ground_plane", "camera_axis"]


@dataclass(frozen=True)
class CorridorRule:
    radius_m: float  # the footprint around the vertical the open fingers sweep
    height_m: float  # how far up the corridor is checked (the approach height above the point)
    other_margin_m: float  # other surfaces above the point by more than this block
    own_margin_m: float  # the target leaf's own surface above this blocks (the slot's top)
    max_blocked_mm2: float  # blocking area, at its own depth, tolerated (slivers brushed aside)


@dataclass(frozen=True)
class CorridorCheck:
    blocked_mm2: float  # surface inside the corridor above its margin, mm² at its own depth
    highest_m: float  # the highest such surface above the point (0 when none)

    def blocked(self, rule: CorridorRule | FingerRule) -> bool:
        return self.blocked_mm2 > rule.max_blocked_mm2


@dataclass(frozen=True)
class VerticalEstimate:
    down_cam: np.ndarray  # unit vector: the gantry's downward vertical in the camera frame
    source: VerticalSource
    tilt_deg: float  # angle between it and the optical axis
    inlier_share: float = 1.0  # ground-plane fit: share of sampled ground points within the tolerance


def _project(points_cam: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    z = np.maximum(points_cam[:, 2], 1e-6)
    return np.stack([calib.fx * points_cam[:, 0] / z + calib.cx, calib.fy * points_cam[:, 1] / z + calib.cy], axis=1)


@dataclass(frozen=True)
class FingerRule:
    """The two open fingers' paths down to the point, beside the slot the corridor covers: each a box
    along the closing axis from `half_opening_m` to `half_opening_m + thickness_m`, `half_width_m`
    across it, each grown by `error_m` (where the gantry really puts them)."""

    half_opening_m: float  # the pads' inner faces from the point, along the closing axis
    thickness_m: float  # each finger along the closing axis
    half_width_m: float  # half the pad width, across the closing axis
    error_m: float  # positioning error: every side of each box grows by this
    margin_m: float  # another surface under a finger this much above the point is met first
    height_m: float
    max_blocked_mm2: float
    own_margin_m: float | None = None  # the target's own surface this high under a finger counts too

    @property
    def reach_m(self) -> float:
        return float(np.hypot(self.half_opening_m + self.thickness_m + self.error_m, self.half_width_m + self.error_m))


@dataclass
class _Above:
    """Known depth pixels inside a vertical cylinder's image bounds, relative to the point."""

    d: np.ndarray  # (N, 3) camera-frame offset from the point
    above_m: np.ndarray  # (N,) height above the point along the vertical
    z_m: np.ndarray  # (N,) each pixel's depth
    labels: np.ndarray  # (N,) each pixel's leaf label


_Box = tuple[int, int, int, int]  # x0, x1, y0, y1: the image's columns [x0, x1), rows [y0, y1)


class Descent:
    """The vertical line from a point up to the approach height, and what its checks share.

    Each check (`check_corridor`, `check_fingers`, each with and without `only`) looks at the
    known depth in a box around this line's image, the box as wide as its radius. Built once per
    candidate, the line's projection is computed once, and after `reserve(radius, low)` the pixels
    in the height band over the widest box are too: a narrower check's box lies inside it (the
    same line, a smaller radius), and its pixels are the wide box's kept to it (the heights are
    per-pixel arithmetic, so equal bits wherever the box is cut; row-major order in the wide box
    kept to the narrow one is the narrow one's row-major order). The stem pixels of `only` are
    shared the same way. So every check gathers the same points in the same order as alone.
    """

    def __init__(self, point_m: np.ndarray, down_cam: np.ndarray, depth_m: np.ndarray, calib: StereoCalibration,
                 height_m: float) -> None:
        down = np.asarray(down_cam, np.float64)
        self.down = down / np.linalg.norm(down)
        self.p = np.asarray(point_m, np.float64)
        self.depth_m, self.calib, self.height_m = depth_m, calib, height_m
        # The cylinder's image bounds: its axis from the point up to the approach height, widened
        # by the radius at the nearest depth along it (p - down·t per sample, as a broadcast).
        axis = self.p[None, :] - self.down[None, :] * np.linspace(0.0, height_m, 9)[:, None]
        axis = axis[axis[:, 2] > 0.02]
        self._bounds: tuple[float, float, float, float, float] | None = None
        if len(axis):
            uv = _project(axis, calib)
            self._bounds = (float(uv[:, 0].min()), float(uv[:, 0].max()), float(uv[:, 1].min()),
                            float(uv[:, 1].max()), float(axis[:, 2].min()))
        # (what, box, rows, cols): what is ("band", low_m) or the `only` mask itself
        self._pixels: list[tuple[object, _Box, np.ndarray, np.ndarray]] = []

    def box(self, radius_m: float) -> _Box | None:
        """The image box that holds the cylinder of `radius_m` around the line; None off the image."""
        if self._bounds is None:
            return None
        u_min, u_max, v_min, v_max, z_near_m = self._bounds
        r_px = radius_m * self.calib.fx / z_near_m
        h, w = self.depth_m.shape
        x0 = int(max(0, np.floor(u_min - r_px)))  # np.floor, not math's: NaN bounds give the whole image
        x1 = int(min(w, np.ceil(u_max + r_px) + 1))
        y0 = int(max(0, np.floor(v_min - r_px)))
        y1 = int(min(h, np.ceil(v_max + r_px) + 1))
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, x1, y0, y1

    def reserve(self, radius_m: float, low_m: float) -> None:
        """Find the height band's pixels for `low_m` over the box of `radius_m` now, for the checks."""
        box = self.box(radius_m)
        if box is not None:
            self._find(("band", low_m), box, None)

    def _find(self, what: object, box: _Box, only: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Row and column (in `box`) of every pixel of `what` in `box`, in row-major order: the
        height band's (`what` = ("band", low_m)) or the set pixels of `only` (`what` is `only`)."""
        x0, x1, y0, y1 = box
        for seen, (bx0, bx1, by0, by1), rows, cols in self._pixels:
            same = seen is what or (isinstance(seen, tuple) and isinstance(what, tuple) and seen == what)
            if same and bx0 <= x0 and x1 <= bx1 and by0 <= y0 and y1 <= by1:
                if (bx0, bx1, by0, by1) == box:
                    return rows, cols
                rows, cols = rows + (by0 - y0), cols + (bx0 - x0)
                sel = (rows >= 0) & (rows < y1 - y0) & (cols >= 0) & (cols < x1 - x0)
                return rows[sel], cols[sel]
        if only is not None:
            mask = only[y0:y1, x0:x1]  # a few pixels (stems)
        else:
            assert isinstance(what, tuple)
            # Most of the box is known depth: its height is computed over the whole box without
            # gathering; only the band's pixels are gathered and measured again (`gather`), so a
            # hair (1 nm, far above float64 rounding) is added to each limit.
            mask = _height_band(self.depth_m[y0:y1, x0:x1], x0, y0, self.calib, self.p, self.down,
                                what[1] - 1e-9, self.height_m + 1e-9)
        rows, cols = nonzero_2d(mask)
        self._pixels.append((what, box, rows, cols))
        return rows, cols

    def gather(self, labels: np.ndarray, radius_m: float, low_m: float,
               only: np.ndarray | None) -> _Above | None:
        """Every pixel the depth map knows within `radius_m` of the line and between `low_m` and
        the line's height above the point (only those set in `only` when given). None when none."""
        box = self.box(radius_m)
        if box is None:
            return None
        x0, x1, y0, y1 = box
        calib, p, down, height_m = self.calib, self.p, self.down, self.height_m
        vv, uu = self._find(only if only is not None else ("band", low_m), box, only)
        zk = self.depth_m[y0:y1, x0:x1][vv, uu].astype(np.float64)
        known = np.isfinite(zk) & (zk > 0)
        if not known.all():  # (in the band all are finite; a non-positive depth is dropped here)
            if not known.any():
                return None
            vv, uu, zk = vv[known], uu[known], zk[known]
        d = np.stack([(uu + x0 - calib.cx) * zk / calib.fx, (vv + y0 - calib.cy) * zk / calib.fy, zk], axis=1) - p
        above_m = -(d @ down)  # height above the point along the vertical
        # Only what stands above the lower margin and inside the radius counts. Both tests on every
        # gathered point at once (einsum's row sums are the same bits on any subset of rows), then
        # one gather of the hits: the same values as narrowing the arrays twice.
        radial2_m2 = np.einsum("ij,ij->i", d, d) - above_m * above_m
        idx = np.flatnonzero((above_m > low_m) & (above_m <= height_m) & (radial2_m2 <= radius_m * radius_m))
        if not idx.size:
            return None
        return _Above(d[idx], above_m[idx], zk[idx], labels[y0:y1, x0:x1][vv[idx], uu[idx]])


def _exact_heights(z_m: np.ndarray, u: np.ndarray, v: np.ndarray, calib: StereoCalibration, p: np.ndarray,
                   down: np.ndarray) -> np.ndarray:
    """Height above `p` along unit `down` of the pixels (u, v) at depths `z_m`: the corridor's own
    arithmetic, operation for operation (every pixel's bits are the same in any array shape)."""
    z = np.asarray(z_m, np.float64)
    out: np.ndarray = (((u - calib.cx) * z / calib.fx - p[0]) * -down[0]
                       - ((v - calib.cy) * z / calib.fy - p[1]) * down[1]
                       - (z - p[2]) * down[2])
    return out


def _height_band(z_box: np.ndarray, x0: int, y0: int, calib: StereoCalibration, p: np.ndarray, down: np.ndarray,
                 lo_m: float, hi_m: float) -> np.ndarray:
    """Bool over `z_box` (the depth of the box at column x0, row y0): lo_m < height <= hi_m, the
    height as `_exact_heights` computes it (NaN and infinite depth: False).

    The height is linear in depth along each pixel's ray: c - z·g(u, v) with c = down·p and
    g = down·ray the ray's component along the vertical, separable in u and v. That form costs 6
    passes over the box where the exact one costs 14, and differs from it by rounding alone: under
    5e-15·(|z|·G + P) metres, G = 1 + max |ray| - 1 bounding |g|'s terms, P = |p|₁ + |lo| + |hi| + 1.
    A pixel can be near a limit only where |z| <= Z = (|c| + max(|lo|, |hi|) + 1) / g_min (with
    g_min > 0, the least g over the box: every ray meets the vertical going down); farther from a
    limit than tol = 1e-9·(Z·G + P), five orders above that rounding, the cheap height decides, and
    every pixel within tol of either limit is measured the exact way. So the mask is the exact one
    (exact ties are real: a terrace of equal depth under the camera axis sits at one height).
    """
    us = np.arange(x0, x0 + z_box.shape[1]) - calib.cx
    vs = np.arange(y0, y0 + z_box.shape[0]) - calib.cy
    g_u = down[2] + down[0] * us / calib.fx
    g_v = down[1] * vs / calib.fy
    g_min = float(g_u.min()) + float(g_v.min()) - 1e-12
    if g_min < 1e-6:  # a ray level with the vertical (not a camera looking down): exact everywhere
        heights = _exact_heights(z_box, np.arange(x0, x0 + z_box.shape[1])[None, :],
                                 np.arange(y0, y0 + z_box.shape[0])[:, None], calib, p, down)
        exact: np.ndarray = (heights > lo_m) & (heights <= hi_m)
        return exact
    c = float(p[0] * down[0] + p[1] * down[1] + p[2] * down[2])
    ray_big = 1.0 + max(abs(us[0]), abs(us[-1])) / calib.fx + max(abs(vs[0]), abs(vs[-1])) / calib.fy
    z_near = (abs(c) + max(abs(lo_m), abs(hi_m)) + 1.0) / g_min
    tol = 1e-9 * (z_near * ray_big + float(np.abs(p).sum()) + abs(lo_m) + abs(hi_m) + 1.0)
    # lo < c - z·g <= hi  <=>  |z·g - mid| < half, away from the limits
    mid, half = c - (lo_m + hi_m) / 2, (hi_m - lo_m) / 2
    s = np.add.outer(g_v, g_u)
    np.multiply(s, z_box, out=s)
    s -= mid
    np.abs(s, out=s)
    band: np.ndarray = s < half - tol
    near_limit = (s <= half + tol) ^ band
    if near_limit.any():
        rows, cols = nonzero_2d(near_limit)
        heights = _exact_heights(z_box[rows, cols], cols + x0, rows + y0, calib, p, down)
        band[rows, cols] = (heights > lo_m) & (heights <= hi_m)
    return band


def _descent(point_m: np.ndarray, down_cam: np.ndarray, depth_m: np.ndarray, calib: StereoCalibration,
             height_m: float, descent: Descent | None) -> Descent:
    """`descent` when it is this point's, vertical and height (validate_point shares one), else a new one."""
    if (descent is not None and descent.depth_m is depth_m and descent.height_m == height_m
            and np.array_equal(descent.p, np.asarray(point_m, np.float64))
            and np.array_equal(descent.down, np.asarray(down_cam, np.float64) / np.linalg.norm(down_cam))):
        return descent
    return Descent(point_m, down_cam, depth_m, calib, height_m)


def _area_mm2(z_m: np.ndarray, calib: StereoCalibration) -> float:
    # Each pixel's footprint at its own depth: a petiole across the corridor is a few mm².
    return float(np.sum((z_m * 1000.0 / calib.fx) ** 2))


def check_corridor(
    point_m: np.ndarray,
    down_cam: np.ndarray,
    depth_m: np.ndarray,
    labels: np.ndarray,
    leaf_id: int,
    calib: StereoCalibration,
    rule: CorridorRule,
    only: np.ndarray | None = None,
    descent: Descent | None = None,
) -> CorridorCheck:
    """What the depth map sees inside the descent corridor above `point_m` (camera frame);
    `only` (bool, image-sized) restricts it to those pixels (the stem mask, say). `descent`: the
    point's `Descent`, shared with its other checks (the same result, less work)."""
    line = _descent(point_m, down_cam, depth_m, calib, rule.height_m, descent)
    pts = line.gather(labels, rule.radius_m, min(rule.other_margin_m, rule.own_margin_m), only)
    if pts is None:
        return CorridorCheck(0.0, 0.0)
    own = pts.labels == leaf_id
    hit = pts.above_m > np.where(own, rule.own_margin_m, rule.other_margin_m)
    if not hit.any():
        return CorridorCheck(0.0, 0.0)
    return CorridorCheck(_area_mm2(pts.z_m[hit], calib), float(pts.above_m[hit].max()))


def finger_low_m(rule: FingerRule) -> float:
    """The lowest height above the point at which anything under a finger can count."""
    return rule.margin_m if rule.own_margin_m is None else min(rule.margin_m, rule.own_margin_m)


def closing_axis(down_cam: np.ndarray, midrib_angle_rad: float) -> np.ndarray:
    """The fingers' closing axis in the camera frame: horizontal (across the vertical) and across
    the midrib, whose image angle sets the wrist yaw (`shared.machine.kinematics.grasp_targets`)."""
    down = _unit(np.asarray(down_cam, np.float64))
    midrib = np.array([np.cos(midrib_angle_rad), np.sin(midrib_angle_rad), 0.0])
    level = midrib - (midrib @ down) * down
    if np.linalg.norm(level) < 1e-9:  # looking along the midrib: any horizontal axis
        level = np.array([1.0, 0.0, 0.0]) - down[0] * down
    return _unit(np.cross(down, _unit(level)))


def check_fingers(
    point_m: np.ndarray,
    down_cam: np.ndarray,
    closing_cam: np.ndarray,
    depth_m: np.ndarray,
    labels: np.ndarray,
    leaf_id: int,
    calib: StereoCalibration,
    rule: FingerRule,
    only: np.ndarray | None = None,
    descent: Descent | None = None,
) -> CorridorCheck:
    """What the depth map sees on the two fingers' paths down beside the point: surfaces other than
    the target leaf's higher than the point by `rule.margin_m` (a neighbouring leaflet there is met
    before the lamina is in the slot: it is pushed onto the target and shoves it out as the pads
    close), and the target's own above `rule.own_margin_m` when set (a leaflet the segmentation
    merged into the target looks like its own lamina). `only` restricts it to those pixels;
    `descent` as for `check_corridor`."""
    line = _descent(point_m, down_cam, depth_m, calib, rule.height_m, descent)
    pts = line.gather(labels, rule.reach_m, finger_low_m(rule), only)
    if pts is None:
        return CorridorCheck(0.0, 0.0)
    down = line.down
    closing = np.asarray(closing_cam, np.float64)
    across = np.cross(down, closing)
    x = np.abs(pts.d @ closing)
    y = np.abs(pts.d @ across)
    e = rule.error_m
    own = pts.labels == leaf_id
    high = ~own & (pts.above_m > rule.margin_m)
    if rule.own_margin_m is not None:
        high |= own & (pts.above_m > rule.own_margin_m)
    hit = ((x >= rule.half_opening_m - e) & (x <= rule.half_opening_m + rule.thickness_m + e)
           & (y <= rule.half_width_m + e) & high)
    if not hit.any():
        return CorridorCheck(0.0, 0.0)
    return CorridorCheck(_area_mm2(pts.z_m[hit], calib), float(pts.above_m[hit].max()))


def slot_tilt_deg(
    point_m: np.ndarray,
    down_cam: np.ndarray,
    closing_cam: np.ndarray,
    depth_m: np.ndarray,
    labels: np.ndarray,
    leaf_id: int,
    calib: StereoCalibration,
    half_opening_m: float,
    half_width_m: float,
    band_m: float,
    min_pixels: int = 20,
    step: int = 2,
) -> float | None:
    """The target lamina's tilt (degrees from level) across the slot, fitted as the grasp physics
    judges it: height = a + b·x + c·y + d·x² over the leaf's own known depth inside the jaw opening
    (x along the closing axis) × the pad width (y), within `band_m` of the point's height; the tilt
    is that of the plane part (b, c) at the point. None with fewer than `min_pixels` pixels.

    The point-tilt rule's 3 mm plane fit is the lamina at the point; what the pads meet is the
    lamina over the whole 30 mm opening, which a curled or twisted leaflet tilts more."""
    # Its own short line, from `band_m` under the point to `band_m` over it: its image box is the
    # slot's, not the whole approach's (the corridor's line reaches 15 cm up).
    # Every `step`-th pixel each way is plenty for four coefficients (a few hundred pixels at 0.4 m).
    down = _unit(np.asarray(down_cam, np.float64))
    if step > 1:
        depth_m, labels = depth_m[::step, ::step], labels[::step, ::step]
        calib = calib.model_copy(update={"fx": calib.fx / step, "fy": calib.fy / step, "cx": calib.cx / step,
                                         "cy": calib.cy / step, "width": depth_m.shape[1], "height": depth_m.shape[0]})
    line = Descent(np.asarray(point_m, np.float64) + down * band_m, down, depth_m, calib, 2 * band_m)
    pts = line.gather(labels, float(np.hypot(half_opening_m, half_width_m)), 0.0, None)
    if pts is None:
        return None
    closing = np.asarray(closing_cam, np.float64)
    x = pts.d @ closing  # the closing axis and the one across it are level: the shifted origin leaves them
    y = pts.d @ np.cross(down, closing)
    sel = (pts.labels == leaf_id) & (np.abs(x) <= half_opening_m) & (np.abs(y) <= half_width_m)
    if int(sel.sum()) < min_pixels:
        return None
    xs, ys = x[sel], y[sel]
    design = np.stack([np.ones(len(xs)), xs, ys, xs * xs], axis=1)
    coef = np.linalg.lstsq(design, pts.above_m[sel] - band_m, rcond=None)[0]
    return float(np.degrees(np.arctan(np.hypot(coef[1], coef[2]))))


def _unit(v: np.ndarray) -> np.ndarray:
    out: np.ndarray = v / np.linalg.norm(v)
    return out


def _inlier_counts(pts: np.ndarray, normals: np.ndarray, offsets: np.ndarray, tolerance_m: float,
                   block: int = 16) -> np.ndarray:
    """Per plane (unit `normals`, `offsets`), how many `pts` lie within `tolerance_m` of it.

    A few planes at a time: each block of residuals stays in cache (all 200 hypotheses against
    4000 points is a 6 MB matrix, and four passes over it cost four times these blocks)."""
    counts = np.empty(len(normals), np.int64)
    pts_t = np.ascontiguousarray(pts.T)
    for k in range(0, len(normals), block):
        residual = normals[k: k + block] @ pts_t
        residual -= offsets[k: k + block, None]
        np.abs(residual, out=residual)
        counts[k: k + block] = np.count_nonzero(residual < tolerance_m, axis=1)
    return counts


def _distinct_triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """`count` rows of three distinct indices in [0, n), each row uniform over the n(n-1)(n-2)
    ordered triples: the second and third draw from the indices the earlier ones left, shifted past
    them. One vectorised draw (200 `Generator.choice` calls cost 4-5 ms a plan)."""
    first = rng.integers(0, n, count)
    second = rng.integers(0, n - 1, count)
    second += second >= first
    low, high = np.minimum(first, second), np.maximum(first, second)
    third = rng.integers(0, n - 2, count)
    third += third >= low
    third += third >= high
    return np.stack([first, second, third], axis=1)


def estimate_vertical(
    depth_m: np.ndarray,
    labels: np.ndarray,
    stem_mask: np.ndarray,
    calib: StereoCalibration,
    *,
    far_share: float = 0.5,
    tolerance_m: float = 0.006,
    min_inlier_share: float = 0.6,
    max_tilt_deg: float = 20.0,
    samples: int = 4000,
    iterations: int = 200,
    seed: int = 0,
) -> VerticalEstimate:
    """The downward vertical in the camera frame from the ground plane under the plant.

    The ground is the far half (`far_share`) of the unlabelled, non-stem depth: soil, tray,
    bench. A plane through it (RANSAC, `tolerance_m`) is level in a greenhouse, so its normal is
    the vertical. The optical axis stands in (source ``camera_axis``) when too little of that
    ground fits one plane (`min_inlier_share`) or the plane is implausibly steep (`max_tilt_deg`:
    the gantry's camera looks down within a few degrees).
    """
    optical = np.array([0.0, 0.0, 1.0])
    fallback = VerticalEstimate(optical, "camera_axis", 0.0, 0.0)
    step = max(1, int(np.sqrt(depth_m.size / 60000)))
    z = depth_m[::step, ::step]
    ground = np.isfinite(z) & (labels[::step, ::step] == 0) & ~stem_mask[::step, ::step]
    if ground.sum() < 200:
        return fallback
    far = ground & (z >= np.quantile(z[ground], 1.0 - far_share))
    vv, uu = nonzero_2d(far)
    zk = z[vv, uu].astype(np.float64)
    pts = np.stack([(uu * step - calib.cx) * zk / calib.fx, (vv * step - calib.cy) * zk / calib.fy, zk], axis=1)
    rng = np.random.default_rng(seed)
    if len(pts) > samples:
        pts = pts[rng.choice(len(pts), samples, replace=False)]
    # Every hypothesis at once: one plane per random triple, all residuals in one product.
    triples = _distinct_triples(rng, len(pts), iterations)
    a, b, c = pts[triples[:, 0]], pts[triples[:, 1]], pts[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    usable = norms >= 1e-9
    normals = normals[usable] / norms[usable, None]
    offsets = np.einsum("ij,ij->i", a[usable], normals)
    if len(normals) == 0:
        return VerticalEstimate(optical, "camera_axis", 0.0, 0.0)
    # Preemptive scoring: every hypothesis against a spread eighth of the points, then the best 16
    # against all of them (a fifth of the residuals; the winner is refitted on its inliers below).
    rough = _inlier_counts(pts[::8], normals, offsets, tolerance_m)
    finalists = np.sort(np.argsort(-rough, kind="stable")[:16])
    counts = _inlier_counts(pts, normals[finalists], offsets[finalists], tolerance_m)
    best = int(finalists[int(np.argmax(counts))])  # the first of equals, as a sequential search keeps
    best_inliers = np.abs(pts @ normals[best] - offsets[best]) < tolerance_m
    share = float(best_inliers.mean())
    if share < min_inlier_share:
        return VerticalEstimate(optical, "camera_axis", 0.0, share)
    # Least-squares refit on the inliers: the normal is the smallest principal axis (the
    # eigenvector of the 3 x 3 scatter matrix with the least eigenvalue: the SVD's vt[2], without
    # decomposing the N x 3 matrix).
    q = pts[best_inliers]
    centred = q - q.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    n = vectors[:, 0]
    down = _unit(n if n[2] > 0 else -n)  # the ground lies away from the camera: down points +z-ish
    tilt = float(np.degrees(np.arccos(np.clip(down[2], -1.0, 1.0))))
    if tilt > max_tilt_deg:
        return VerticalEstimate(optical, "camera_axis", 0.0, share)
    return VerticalEstimate(down, "ground_plane", tilt, share)
