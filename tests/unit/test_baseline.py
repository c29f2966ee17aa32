"""The plain classical baseline on a synthetic rectified pair: one green disc leaf above brown soil."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bench.baseline import plan_baseline
from shared.calibration import StereoCalibration

W, H = 640, 480
CALIB = StereoCalibration(width=W, height=H, fx=600.0, fy=600.0, cx=319.5, cy=239.5, baseline_m=0.08)
DISC_UV, DISC_R_PX = (440, 240), 80
Z_DISC, Z_SOIL = 0.35, 0.5


def _texture(rng: np.random.Generator, colour: tuple[float, float, float], width: int) -> np.ndarray:
    noise = cv2.GaussianBlur(rng.normal(0, 1, (H, width)).astype(np.float32), (0, 0), 1.2)
    tex = np.asarray(colour, np.float32)[None, None, :] + 40.0 * noise[..., None]
    return np.clip(tex, 0, 255)


def synthetic_pair(with_leaf: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Fronto-parallel layers: each camera samples the layer it sees, textures fixed in left coordinates."""
    rng = np.random.default_rng(7)
    pad = 200
    soil = _texture(rng, (60, 80, 110), W + pad)  # BGR brown
    leaf = _texture(rng, (50, 150, 60), W + pad)  # BGR green
    d_disc = CALIB.fx * CALIB.baseline_m / Z_DISC
    d_soil = CALIB.fx * CALIB.baseline_m / Z_SOIL
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)

    def view(shift_disc: float, shift_soil: float) -> np.ndarray:
        xd = xx + shift_disc
        on_disc = with_leaf & (np.hypot(xd - DISC_UV[0], yy - DISC_UV[1]) <= DISC_R_PX)
        leaf_px = cv2.remap(leaf, xd, yy, cv2.INTER_LINEAR)
        soil_px = cv2.remap(soil, xx + shift_soil, yy, cv2.INTER_LINEAR)
        return np.where(on_disc[..., None], leaf_px, soil_px).astype(np.uint8)

    return view(0.0, 0.0), view(d_disc, d_soil)


def test_picks_the_inward_point_of_an_isolated_disc_leaf() -> None:
    left, right = synthetic_pair()
    result = plan_baseline(left, right, CALIB)
    assert result.status == "ok" and result.pixel is not None and result.point_m is not None
    assert np.hypot(result.pixel[0] - DISC_UV[0], result.pixel[1] - DISC_UV[1]) <= 8.0
    assert result.point_m[2] == pytest.approx(Z_DISC, abs=0.01)
    assert result.timing_ms["total"] > 0


def test_no_green_means_no_target() -> None:
    left, right = synthetic_pair(with_leaf=False)
    assert plan_baseline(left, right, CALIB).status == "no_target"
