"""Pre-grasp validation: the point lies in the workspace and the gripper's corridor above it is free."""

from __future__ import annotations

import numpy as np

from services.grasp.config import GraspConfig
from shared.calibration import StereoCalibration

__all__ = ["validate_point"]


def validate_point(
    pixel: tuple[int, int],
    point_m: np.ndarray,
    leaf_id: int,
    depth_m: np.ndarray,
    labels: np.ndarray,
    stem_mask: np.ndarray,
    calib: StereoCalibration,
    config: GraspConfig,
) -> str | None:
    """None when the grasp may be attempted, else the reason it may not."""
    if not np.all(np.isfinite(point_m)):
        return "no depth at the point"
    near, far = config.workspace_depth_m
    if not near <= point_m[2] <= far:
        return f"depth {point_m[2]:.3f} m outside the workspace {near}–{far} m"
    if max(abs(point_m[0]), abs(point_m[1])) > config.workspace_half_width_m:
        return "point outside the reachable workspace"
    # The fingers descend vertically around the point: anything clearly above it within the
    # gripper's radius (another leaf, a stem) would be hit first.
    u, v = pixel
    r_px = int(np.ceil(config.gripper_clearance_radius_m * calib.fx / point_m[2]))
    h, w = labels.shape
    x0, x1, y0, y1 = max(0, u - r_px), min(w, u + r_px + 1), max(0, v - r_px), min(h, v + r_px + 1)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disk = (xx - u) ** 2 + (yy - v) ** 2 <= r_px * r_px
    lab = labels[y0:y1, x0:x1]
    z = depth_m[y0:y1, x0:x1]
    # Any surface but the target leaf counts, segmented or not: an unsegmented leaf fragment or
    # petiole is as solid to a finger as a labelled one.
    other = disk & ((lab != leaf_id) | stem_mask[y0:y1, x0:x1])
    above = other & np.isfinite(z) & (z < point_m[2] - config.corridor_margin_m)
    # Each pixel's area at its own depth: a petiole across the corridor is a few mm², not a share.
    blocked_mm2 = float(np.sum((z[above] * 1000.0 / calib.fx) ** 2))
    if blocked_mm2 > config.corridor_max_blocked_mm2:
        return f"approach corridor blocked by another leaf or a stem ({blocked_mm2:.0f} mm² above the point)"
    return None
