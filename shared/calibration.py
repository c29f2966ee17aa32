"""Stereo calibration per CONTRACTS.md: load, validate and (for unrectified rigs) rectify.

A rectified calibration gives everything depth needs: Z = fx * baseline_m / (d + doffs_px).
An unrectified one (two intrinsic matrices, distortion, R, T as OpenCV's stereoCalibrate gives
them) is turned into a rectified calibration plus the remap tables that rectify each image.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.errors import BadInput

__all__ = [
    "StereoCalibration",
    "UnrectifiedCalibration",
    "Rectifier",
    "load_calibration",
    "parse_calibration",
]


class StereoCalibration(BaseModel):
    """A rectified stereo pair: the LEFT rectified camera's pinhole model plus the baseline."""

    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    baseline_m: float = Field(gt=0)
    rectified: bool = True
    doffs_px: float = 0.0

    @field_validator("rectified")
    @classmethod
    def _must_be_rectified(cls, value: bool) -> bool:
        if not value:
            raise ValueError("a StereoCalibration describes a rectified pair; use the unrectified form")
        return value

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Metric depth (m) from left-image disparity (px); NaN where disparity is unknown."""
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = disparity_px.astype(np.float32) + np.float32(self.doffs_px)
            depth = np.float32(self.fx * self.baseline_m) / denom
        depth[~(denom > 0)] = np.nan
        return depth

    def disparity_from_depth(self, depth_m: float) -> float:
        """Disparity (px) a point at `depth_m` has in this rig."""
        return self.fx * self.baseline_m / depth_m - self.doffs_px

    def scaled(self, factor: float) -> StereoCalibration:
        """The calibration of the same rig with images resized by `factor` (pixel-centre convention)."""
        return self.model_copy(
            update={
                "width": round(self.width * factor),
                "height": round(self.height * factor),
                "fx": self.fx * factor,
                "fy": self.fy * factor,
                "cx": (self.cx + 0.5) * factor - 0.5,
                "cy": (self.cy + 0.5) * factor - 0.5,
                "doffs_px": self.doffs_px * factor,
            }
        )

    def ray_directions(self) -> np.ndarray:
        """Unit-free camera rays (x/z, y/z) per pixel, shape (H, W, 2), float32."""
        u = (np.arange(self.width, dtype=np.float32) - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float32) - self.cy) / self.fy
        rays = np.empty((self.height, self.width, 2), np.float32)
        rays[..., 0] = u[None, :]
        rays[..., 1] = v[:, None]
        return rays


class UnrectifiedCalibration(BaseModel):
    """Raw stereoCalibrate output: K1, D1, K2, D2 and the right camera's pose R, T (metres)."""

    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    K1: list[list[float]]
    D1: list[float]
    K2: list[list[float]]
    D2: list[float]
    R: list[list[float]]
    T: list[float]
    rectified: bool = False

    @field_validator("K1", "K2", "R")
    @classmethod
    def _three_by_three(cls, value: list[list[float]]) -> list[list[float]]:
        if len(value) != 3 or any(len(row) != 3 for row in value):
            raise ValueError("must be a 3x3 matrix")
        return value

    @field_validator("T")
    @classmethod
    def _three_vector(cls, value: list[float]) -> list[float]:
        if len(value) != 3 or float(np.linalg.norm(value)) <= 0:
            raise ValueError("must be a non-zero 3-vector in metres")
        return value


@dataclass(frozen=True)
class Rectifier:
    """Remap tables that turn a raw pair into the rectified pair `calibration` describes."""

    calibration: StereoCalibration
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]

    @classmethod
    def from_unrectified(cls, raw: UnrectifiedCalibration) -> Rectifier:
        import cv2

        size = (raw.width, raw.height)
        k1, k2 = np.array(raw.K1, np.float64), np.array(raw.K2, np.float64)
        d1 = np.array(raw.D1 or [0.0] * 5, np.float64).reshape(1, -1)
        d2 = np.array(raw.D2 or [0.0] * 5, np.float64).reshape(1, -1)
        r, t = np.array(raw.R, np.float64), np.array(raw.T, np.float64).reshape(3, 1)
        r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(k1, d1, k2, d2, size, r, t, alpha=0)
        maps_left = cv2.initUndistortRectifyMap(k1, d1, r1, p1, size, cv2.CV_16SC2)
        maps_right = cv2.initUndistortRectifyMap(k2, d2, r2, p2, size, cv2.CV_16SC2)
        calibration = StereoCalibration(
            width=raw.width,
            height=raw.height,
            fx=float(p1[0, 0]),
            fy=float(p1[1, 1]),
            cx=float(p1[0, 2]),
            cy=float(p1[1, 2]),
            baseline_m=float(abs(p2[0, 3] / p2[0, 0])),
            doffs_px=float(p2[0, 2] - p1[0, 2]),
        )
        return cls(calibration, maps_left, maps_right)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        return (
            cv2.remap(left, *self.maps_left, cv2.INTER_LINEAR),
            cv2.remap(right, *self.maps_right, cv2.INTER_LINEAR),
        )


def _describe(error: ValidationError) -> str:
    first = error.errors()[0]
    field = ".".join(str(part) for part in first["loc"]) or "calibration"
    return f"calibration field '{field}': {first['msg']}"


def parse_calibration(data: Any) -> StereoCalibration | Rectifier:
    """Validate a decoded calibration JSON object; BadInput names the bad field."""
    if not isinstance(data, dict):
        raise BadInput("calibration must be a JSON object", code="bad_calibration")
    try:
        if data.get("rectified", True) is False:
            return Rectifier.from_unrectified(UnrectifiedCalibration.model_validate(data))
        return StereoCalibration.model_validate(data)
    except ValidationError as exc:
        raise BadInput(_describe(exc), code="bad_calibration") from exc


def load_calibration(path: Path) -> StereoCalibration | Rectifier:
    """Read and validate a calibration file (CONTRACTS.md format)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise BadInput(f"calibration file {path} does not exist", code="bad_calibration") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInput(f"calibration file {path} is not valid JSON: {exc}", code="bad_calibration") from exc
    return parse_calibration(data)
