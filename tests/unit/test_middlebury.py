"""Our SGBM backend on real plant photographs (Middlebury) against plain OpenCV SGBM; the PFM reader."""

from __future__ import annotations

import numpy as np
import pytest

from bench.middlebury import (
    DATA_DIR,
    StereoSample,
    disparity_errors,
    load_aloe,
    load_jadeplant_q,
    plain_sgbm,
    read_pfm,
)
from services.perception.depth import DepthConfig, SgbmDepth

needs_data = pytest.mark.skipif(
    not DATA_DIR.is_dir(), reason=f"Middlebury pairs not found at {DATA_DIR} (the shared data folder is absent)"
)


@needs_data
@pytest.mark.parametrize(
    "load, min_depth_m, max_depth_m, bound",
    [
        # Measured when this test was written: ours 0.084 / 0.044, plain SGBM 0.217 / 0.092.
        (load_jadeplant_q, 1.6, 4.0, 0.12),
        (load_aloe, 1.2, 25.0, 0.08),  # the nominal Aloe calibration (fx*b = 100) maps depth to disparity
    ],
    ids=["jadeplant_Q", "aloe"],
)
def test_our_sgbm_beats_plain_sgbm_on_real_plants(load, min_depth_m, max_depth_m, bound):
    sample: StereoSample = load()
    backend = SgbmDepth(DepthConfig(downscale=1.0, min_depth_m=min_depth_m, max_depth_m=max_depth_m))
    lo, num = backend.window(sample.calibration)
    assert lo <= np.nanmin(sample.gt_disparity_px[sample.nonoccluded]) + 1  # the window covers the scene
    assert lo + num >= np.nanmax(sample.gt_disparity_px[sample.nonoccluded])
    ours = disparity_errors(backend.disparity(sample.left_bgr, sample.right_bgr, sample.calibration), sample)
    plain = disparity_errors(plain_sgbm(sample), sample)
    print(f"\n{sample.name}: ours {ours}\n{sample.name}: plain {plain}")
    assert ours["bad2_known"] < bound
    assert ours["bad2_known"] < plain["bad2_known"]
    assert ours["bad2_all"] < plain["bad2_all"]  # not by leaving the hard pixels unknown
    assert ours["coverage"] > 0.75


@needs_data
def test_loaders_give_consistent_samples():
    for sample in (load_jadeplant_q(), load_aloe()):
        h, w = sample.left_bgr.shape[:2]
        assert sample.right_bgr.shape == sample.left_bgr.shape
        assert sample.gt_disparity_px.shape == sample.nonoccluded.shape == (h, w)
        assert (sample.calibration.width, sample.calibration.height) == (w, h)
        known = sample.gt_disparity_px[sample.nonoccluded]
        assert np.isfinite(known).all() and (known > 0).all()
        assert known.max() <= sample.max_disparity_px + 1e-3
        assert sample.nonoccluded.mean() > 0.5


def _write_pfm(path, image: np.ndarray, *, little_endian: bool = True, colour: bool = False) -> None:
    """PFM as Middlebury writes it: rows from the bottom up, the scale's sign gives the byte order."""
    data = np.flipud(image).astype("<f4" if little_endian else ">f4")
    if colour:
        data = np.repeat(data[..., None], 3, axis=2)
    h, w = image.shape
    header = f"{'PF' if colour else 'Pf'}\n{w} {h}\n{-1.0 if little_endian else 1.0}\n".encode()
    path.write_bytes(header + data.tobytes())


@pytest.mark.parametrize("little_endian", [True, False], ids=["little-endian", "big-endian"])
def test_read_pfm_orders_rows_top_to_bottom(tmp_path, little_endian):
    image = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.inf]], np.float32)  # row 0 is the top row
    path = tmp_path / "disp.pfm"
    _write_pfm(path, image, little_endian=little_endian)
    raw = path.read_bytes()
    # The bytes really are bottom-up: the first stored value is the bottom-left pixel.
    assert np.frombuffer(raw[-24:-20], "<f4" if little_endian else ">f4")[0] == 4.0
    out = read_pfm(path)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_array_equal(out, image)


def test_read_pfm_colour_and_bad_files(tmp_path):
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    path = tmp_path / "colour.pfm"
    _write_pfm(path, image, colour=True)
    np.testing.assert_array_equal(read_pfm(path), image)
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n4 3\n255\n" + bytes(36))
    with pytest.raises(ValueError, match="not a PFM"):
        read_pfm(bad)
