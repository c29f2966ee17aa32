"""The `--scenes DIR` layout: every sub-folder holding left.png, right.png and calib.json is a scene."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.calibration import Rectifier, StereoCalibration, load_calibration
from shared.errors import BadInput
from shared.images import read_image

__all__ = ["StereoInput", "scene_dirs", "load_stereo_input"]

SCENE_FILES = ("left.png", "right.png", "calib.json")


@dataclass
class StereoInput:
    left_bgr: np.ndarray
    right_bgr: np.ndarray
    calibration: StereoCalibration | Rectifier


def scene_dirs(root: Path) -> list[Path]:
    """Scene folders under `root`, in name order; BadInput when `root` is not a folder."""
    root = Path(root)
    if not root.is_dir():
        raise BadInput(f"--scenes {root} is not a folder", code="bad_scenes_dir")
    return sorted(p for p in root.iterdir() if p.is_dir() and all((p / f).exists() for f in SCENE_FILES))


def load_stereo_input(left: Path, right: Path, calib: Path) -> StereoInput:
    """Read a pair and its calibration; BadInput names the file or field that is wrong."""
    calibration = load_calibration(calib)
    left_bgr = read_image(left)
    right_bgr = read_image(right)
    cal = calibration.calibration if isinstance(calibration, Rectifier) else calibration
    if left_bgr.shape != right_bgr.shape:
        raise BadInput(f"{left} is {left_bgr.shape[1]}x{left_bgr.shape[0]} but {right} is "
                       f"{right_bgr.shape[1]}x{right_bgr.shape[0]}", code="size_mismatch")
    if left_bgr.shape[:2] != (cal.height, cal.width):
        raise BadInput(f"images are {left_bgr.shape[1]}x{left_bgr.shape[0]} but {calib} says "
                       f"{cal.width}x{cal.height}", code="size_mismatch")
    return StereoInput(left_bgr, right_bgr, calibration)
