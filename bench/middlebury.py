"""The real Middlebury plant pairs in ../shared/data: loaders and disparity error metrics."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from shared.calibration import StereoCalibration

__all__ = ["DATA_DIR", "StereoSample", "load_jadeplant_q", "load_aloe", "disparity_errors", "plain_sgbm"]

DATA_DIR = Path(__file__).resolve().parents[2] / "shared" / "data"


@dataclass
class StereoSample:
    name: str
    left_bgr: np.ndarray
    right_bgr: np.ndarray
    gt_disparity_px: np.ndarray  # NaN unknown
    nonoccluded: np.ndarray  # bool
    calibration: StereoCalibration
    max_disparity_px: float


def read_pfm(path: Path) -> np.ndarray:
    """PFM (Middlebury): header, scale (negative = little-endian), rows stored bottom to top."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path} is not a PFM file")
        width, height = (int(v) for v in f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    channels = 3 if kind == b"PF" else 1
    img = data.reshape(height, width, channels)[..., 0] if channels == 3 else data.reshape(height, width)
    return np.flipud(img).astype(np.float32)


def _calib_txt(path: Path) -> dict[str, str]:
    return {k.strip(): v.strip() for k, v in (line.split("=", 1) for line in path.read_text().splitlines() if "=" in line)}


def load_jadeplant_q(root: Path = DATA_DIR) -> StereoSample:
    folder = root / "middlebury2014_jadeplant_Q"
    cal = _calib_txt(folder / "calib.txt")
    cam0 = [float(v) for v in re.findall(r"[-\d.]+", cal["cam0"])]
    left = cv2.imread(str(folder / "im0.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(folder / "im1.png"), cv2.IMREAD_COLOR)
    gt = read_pfm(folder / "disp0GT.pfm")
    gt[~np.isfinite(gt)] = np.nan
    nonocc = cv2.imread(str(folder / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255
    calib = StereoCalibration(
        width=int(cal["width"]), height=int(cal["height"]), fx=cam0[0], fy=cam0[4], cx=cam0[2], cy=cam0[5],
        baseline_m=float(cal["baseline"]) / 1000.0, doffs_px=float(cal["doffs"]),
    )
    return StereoSample("jadeplant_Q", left, right, gt, nonocc & np.isfinite(gt), calib, float(cal["vmax"]))


def load_aloe(root: Path = DATA_DIR) -> StereoSample:
    """Aloe (2006, third size) has no metric calibration here: a nominal one maps disparity 1:1."""
    folder = root / "middlebury2006_aloe"
    left = cv2.imread(str(folder / "view1.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(folder / "view5.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(folder / "disp1.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    gt = np.where(raw > 0, raw / 3.0, np.nan).astype(np.float32)
    h, w = gt.shape
    # Z = fx·b/d with fx·b = 100: any depth window maps to a disparity window.
    calib = StereoCalibration(width=w, height=h, fx=100.0, fy=100.0, cx=(w - 1) / 2, cy=(h - 1) / 2, baseline_m=1.0)
    return StereoSample("aloe", left, right, gt, np.isfinite(gt), calib, float(np.nanmax(gt)))


def disparity_errors(pred_px: np.ndarray, sample: StereoSample) -> dict[str, float]:
    """bad-2 (share of evaluated pixels off by > 2 px, unknown counted bad), EPE on known, coverage."""
    mask = sample.nonoccluded
    gt = sample.gt_disparity_px[mask]
    pred = pred_px[mask]
    known = np.isfinite(pred)
    err = np.abs(pred[known] - gt[known])
    return {
        "bad2_all": float(((~known).sum() + (err > 2).sum()) / mask.sum()),
        "bad2_known": float((err > 2).mean()) if err.size else 1.0,
        "epe_known_px": float(err.mean()) if err.size else float("nan"),
        "coverage": float(known.mean()),
    }


def plain_sgbm(sample: StereoSample) -> np.ndarray:
    """What a user would write first: cv2.StereoSGBM with default settings and enough disparities."""
    num = int(np.ceil((sample.max_disparity_px + 1) / 16.0)) * 16
    matcher = cv2.StereoSGBM.create(minDisparity=0, numDisparities=num, blockSize=5)
    raw = matcher.compute(cv2.cvtColor(sample.left_bgr, cv2.COLOR_BGR2GRAY), cv2.cvtColor(sample.right_bgr, cv2.COLOR_BGR2GRAY))
    disp = raw.astype(np.float32) / 16.0
    disp[raw < 0] = np.nan
    return disp
