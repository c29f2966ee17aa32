"""Stereo depth backends: OpenCV semi-global matching (default) and RAFT-Stereo over onnxruntime.

Both return left-image disparity in full-resolution pixels (float32, NaN unknown); the caller
turns it into depth with the calibration (Z = fx·b / (d + doffs)).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, Field

from shared.calibration import StereoCalibration
from shared.errors import BadInput, ModelError
from shared.onnx_session import open_onnx_session

__all__ = ["DepthConfig", "DepthBackend", "SgbmDepth", "RaftOnnxDepth", "make_depth_backend"]

logger = logging.getLogger(__name__)


class DepthConfig(BaseModel):
    backend: str = Field("sgbm", pattern="^(sgbm|raft_onnx)$")
    # The wrist camera images a plant from 0.3–0.7 m; a narrower window is fewer disparities to search.
    min_depth_m: float = Field(0.28, gt=0)
    max_depth_m: float = Field(0.75, gt=0)
    downscale: float = Field(0.4, gt=0, le=1.0, description="SGBM runs at this image scale")
    block_size_px: int = Field(5, ge=1, le=11)
    uniqueness_ratio: int = Field(8, ge=0, le=50)
    lr_max_diff_px: int = Field(1, description="left-right consistency tolerance (processing px)")
    speckle_window_px: int = Field(120, ge=0)
    speckle_range_px: int = Field(2, ge=0)
    raft_model_path: Path | None = None
    threads: int = Field(1, ge=1)


class DepthBackend(ABC):
    name: str

    @abstractmethod
    def disparity(self, left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration) -> np.ndarray:
        """Left-image disparity at full resolution (px), NaN where unknown."""


def _check_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalibration) -> None:
    if left.shape != right.shape:
        raise BadInput(f"left image is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}",
                       code="size_mismatch")
    if (left.shape[1], left.shape[0]) != (calib.width, calib.height):
        raise BadInput(
            f"images are {left.shape[1]}x{left.shape[0]} but the calibration says {calib.width}x{calib.height}",
            code="size_mismatch",
        )


class SgbmDepth(DepthBackend):
    """StereoSGBM in 3-way mode on a downscaled pair, window from the working depth range."""

    name = "sgbm"

    def __init__(self, config: DepthConfig) -> None:
        if config.min_depth_m >= config.max_depth_m:
            raise BadInput("min_depth_m must be below max_depth_m", code="bad_config")
        self.config = config
        self._matchers: dict[tuple[int, int], cv2.StereoSGBM] = {}

    def window(self, calib: StereoCalibration) -> tuple[int, int]:
        """(minDisparity, numDisparities) at processing scale for the configured depth range."""
        c = calib.scaled(self.config.downscale)
        d_lo = c.disparity_from_depth(self.config.max_depth_m)
        d_hi = c.disparity_from_depth(self.config.min_depth_m)
        min_disp = max(0, int(np.floor(d_lo)) - 1)
        num = int(np.ceil((d_hi - min_disp + 2) / 16.0)) * 16
        return min_disp, max(16, num)

    def _matcher(self, min_disp: int, num: int) -> cv2.StereoSGBM:
        key = (min_disp, num)
        if key not in self._matchers:
            bs = self.config.block_size_px
            self._matchers[key] = cv2.StereoSGBM.create(
                minDisparity=min_disp,
                numDisparities=num,
                blockSize=bs,
                P1=8 * bs * bs,
                P2=32 * bs * bs,
                disp12MaxDiff=self.config.lr_max_diff_px,
                uniquenessRatio=self.config.uniqueness_ratio,
                speckleWindowSize=self.config.speckle_window_px,
                speckleRange=self.config.speckle_range_px,
                preFilterCap=31,
                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
            )
        return self._matchers[key]

    def disparity(self, left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration) -> np.ndarray:
        _check_pair(left_bgr, right_bgr, calib)
        scale = self.config.downscale
        min_disp, num = self.window(calib)
        left_g = _gray(left_bgr)
        right_g = _gray(right_bgr)
        if scale != 1.0:
            size = (round(calib.width * scale), round(calib.height * scale))
            left_g = cv2.resize(left_g, size, interpolation=cv2.INTER_AREA)
            right_g = cv2.resize(right_g, size, interpolation=cv2.INTER_AREA)
        # SGBM leaves the first minDisparity+numDisparities columns unmatched; padding both images
        # on the left lets every pixel whose match lies inside the right image be matched.
        pad = min_disp + num
        left_p = cv2.copyMakeBorder(left_g, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        right_p = cv2.copyMakeBorder(right_g, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        raw = self._matcher(min_disp, num).compute(left_p, right_p)[:, pad:]
        disp = raw.astype(np.float32) / 16.0
        valid = raw > (min_disp * 16)
        # A match into the replicated padding is not a real match.
        cols = np.arange(disp.shape[1], dtype=np.float32)[None, :]
        valid &= (cols - disp) >= 0
        disp[~valid] = np.nan
        return _upscale_disparity(disp, 1.0 / scale, (calib.width, calib.height))


def _gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _upscale_disparity(disp: np.ndarray, factor: float, size: tuple[int, int]) -> np.ndarray:
    """Resize a disparity map to `size`, multiplying values by `factor`; unknown stays unknown."""
    if disp.shape[1] == size[0] and disp.shape[0] == size[1]:
        return disp
    valid = np.isfinite(disp)
    filled = np.where(valid, disp, 0.0).astype(np.float32)
    up = cv2.resize(filled, size, interpolation=cv2.INTER_LINEAR)
    weight = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = up / weight * np.float32(factor)
    # Near unknown pixels the interpolation would mix in nothing reliable: keep only well-supported ones.
    out[weight < 0.99] = np.nan
    return out.astype(np.float32)


class RaftOnnxDepth(DepthBackend):
    """RAFT-Stereo exported to ONNX: inputs `left`, `right` float32 [1,3,H,W] RGB 0–255.

    H and W are padded to multiples of 32 (replicate) and the output unpadded; the network's
    full-resolution output is the NEGATIVE disparity (flow x of left→right), so it is negated.
    """

    name = "raft_onnx"

    def __init__(self, config: DepthConfig) -> None:
        self.session = open_onnx_session(config.raft_model_path, config.threads, "RAFT-Stereo",
                                         "raft_model_path (depth backend raft_onnx)")
        path = Path(config.raft_model_path or "")
        names = [i.name for i in self.session.get_inputs()]
        if sorted(names) != ["left", "right"]:
            raise ModelError(f"RAFT-Stereo model {path} has inputs {names}, expected 'left' and 'right'",
                             code="model_malformed")
        for inp in self.session.get_inputs():
            if len(inp.shape) != 4 or inp.shape[1] not in (3, "3"):
                raise ModelError(f"RAFT-Stereo model {path} input {inp.name} has shape {inp.shape}, "
                                 "expected [1,3,H,W]", code="model_malformed")
        self.path = path

    def disparity(self, left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration) -> np.ndarray:
        _check_pair(left_bgr, right_bgr, calib)
        h, w = left_bgr.shape[:2]
        ph, pw = (-h) % 32, (-w) % 32

        def prep(img: np.ndarray) -> np.ndarray:
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
            rgb = cv2.copyMakeBorder(rgb, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
            return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None].astype(np.float32))

        outputs = self.session.run(None, {"left": prep(left_bgr), "right": prep(right_bgr)})
        flow = np.asarray(outputs[-1], np.float32)  # the last output is the full-resolution one
        flow = flow.reshape(flow.shape[-2], flow.shape[-1]) if flow.ndim == 4 and flow.shape[1] == 1 else flow
        if flow.ndim == 4:  # [1, 2, H, W] flow: x component
            flow = flow[0, 0]
        flow = np.squeeze(flow)
        if flow.shape != (h + ph, w + pw):
            raise ModelError(f"RAFT-Stereo output has shape {flow.shape}, expected {(h + ph, w + pw)}",
                             code="model_malformed")
        disp = -flow[:h, :w]
        disp[~(disp > 0)] = np.nan
        return disp.astype(np.float32)


def make_depth_backend(config: DepthConfig) -> DepthBackend:
    if config.backend == "raft_onnx":
        return RaftOnnxDepth(config)
    return SgbmDepth(config)
