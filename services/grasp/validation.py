"""Pre-grasp validation: the point lies in the workspace, the fingers' corridor above it is free,
no stem stands beside it and the lamina across the slot is not too steep (`services.grasp.corridor`
measures each in 3D)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from services.grasp.config import GraspConfig
from services.grasp.corridor import (
    CorridorRule,
    Descent,
    FingerRule,
    check_corridor,
    check_fingers,
    closing_axis,
    finger_low_m,
    slot_tilt_deg,
)
from shared.calibration import StereoCalibration

__all__ = ["validate_point", "corridor_rule", "finger_rule"]


def corridor_rule(config: GraspConfig, extra_margin_mm: float = 0.0) -> CorridorRule:
    return CorridorRule(
        radius_m=config.gripper_clearance_radius_m + extra_margin_mm / 1000.0,
        height_m=config.corridor_height_m,
        other_margin_m=-config.corridor_slot_below_m if config.corridor_slot_below_m > 0 else config.corridor_margin_m,
        own_margin_m=config.corridor_own_margin_m,
        max_blocked_mm2=config.corridor_max_blocked_mm2,
    )


def finger_rule(config: GraspConfig, extra_margin_mm: float = 0.0) -> FingerRule:
    return FingerRule(
        half_opening_m=config.gripper_clearance_radius_m,
        thickness_m=config.finger_thickness_m,
        half_width_m=config.finger_pad_width_m / 2,
        error_m=(config.finger_error_mm + extra_margin_mm) / 1000.0,
        margin_m=config.finger_margin_m,
        height_m=config.corridor_height_m,
        max_blocked_mm2=config.finger_max_blocked_mm2,
        own_margin_m=config.finger_own_margin_m,
    )


def validate_point(
    pixel: tuple[int, int],
    point_m: np.ndarray,
    leaf_id: int,
    depth_m: np.ndarray,
    labels: np.ndarray,
    stem_mask: np.ndarray,
    calib: StereoCalibration,
    config: GraspConfig,
    down_cam: np.ndarray | None = None,
    extra_margin_mm: float = 0.0,
    midrib_angle_rad: float | None = None,
) -> str | None:
    """None when the grasp may be attempted, else the reason it may not. `down_cam`: the gantry's
    vertical in the camera frame (default the optical axis); `extra_margin_mm` widens the
    corridor and the stem clearance when that vertical is uncertain."""
    if not np.all(np.isfinite(point_m)):
        return "no depth at the point"
    near, far = config.workspace_depth_m
    if not near <= point_m[2] <= far:
        return f"depth {point_m[2]:.3f} m outside the workspace {near}–{far} m"
    if max(abs(point_m[0]), abs(point_m[1])) > config.workspace_half_width_m:
        return "point outside the reachable workspace"
    down = np.array([0.0, 0.0, 1.0]) if down_cam is None else np.asarray(down_cam, np.float64)
    rule = corridor_rule(config, extra_margin_mm)
    # Every check below looks along the same vertical line: one Descent holds its image box, the
    # height band over the widest box (the fingers' when they are checked; the corridor's box lies
    # inside it) and the stem pixels there, and each check slices them (the same results).
    line = Descent(point_m, down, depth_m, calib, rule.height_m)
    fingers = finger_rule(config, extra_margin_mm)
    finger_check = config.finger_check and midrib_angle_rad is not None
    low_m = min(rule.other_margin_m, rule.own_margin_m)
    line.reserve(max(rule.radius_m, fingers.reach_m) if finger_check and finger_low_m(fingers) == low_m
                 else rule.radius_m, low_m)
    corridor = check_corridor(point_m, down, depth_m, labels, leaf_id, calib, rule, descent=line)
    if corridor.blocked(rule):
        return (f"approach corridor blocked ({corridor.blocked_mm2:.0f} mm² of surface up to "
                f"{corridor.highest_m * 1000:.0f} mm above the point)")
    # The fingers close across the midrib: the finger and slot-tilt checks share that axis.
    closing = None if midrib_angle_rad is None else closing_axis(down, midrib_angle_rad)
    if finger_check:
        assert closing is not None
        under = check_fingers(point_m, down, closing, depth_m, labels, leaf_id, calib, fingers, descent=line)
        if under.blocked(fingers):
            return (f"a finger's path blocked ({under.blocked_mm2:.0f} mm² of another surface up to "
                    f"{under.highest_m * 1000:.0f} mm above the point)")
        if config.finger_stems:
            stem_rule = replace(fingers, margin_m=-config.finger_stem_below_mm / 1000.0, own_margin_m=None,
                                max_blocked_mm2=0.0)
            if check_fingers(point_m, down, closing, depth_m, labels, -1, calib, stem_rule,
                             only=stem_mask, descent=line).blocked_mm2 > 0:
                return "a stem under a finger's path"
    if config.max_slot_tilt_deg < 90.0 and closing is not None:
        tilt = slot_tilt_deg(point_m, down, closing, depth_m, labels, leaf_id, calib,
                             config.gripper_clearance_radius_m, config.finger_pad_width_m / 2,
                             config.corridor_own_margin_m)
        if tilt is not None and tilt > config.max_slot_tilt_deg:
            return f"lamina tilted {tilt:.0f}° across the slot, at most {config.max_slot_tilt_deg:g}°"
    clearance_mm = config.stem_clearance_mm + extra_margin_mm
    stems = check_corridor(point_m, down, depth_m, labels, -1, calib,
                           CorridorRule(clearance_mm / 1000.0, config.corridor_height_m,
                                        -config.stem_below_point_mm / 1000.0, 0.0, 0.0), only=stem_mask,
                           descent=line)
    if stems.blocked_mm2 > 0 and clearance_mm > 0:
        return f"a stem within {clearance_mm:g} mm of the descent"
    return None
