import json

import cv2
import numpy as np
import pytest

from shared.calibration import Rectifier, StereoCalibration, load_calibration, parse_calibration
from shared.errors import BadInput

GOOD = {"width": 1440, "height": 1080, "fx": 1300.0, "fy": 1300.0, "cx": 719.5, "cy": 539.5,
        "baseline_m": 0.08, "rectified": True}


def test_rectified_calibration_round_trip(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(GOOD))
    calib = load_calibration(path)
    assert isinstance(calib, StereoCalibration)
    z = calib.depth_from_disparity(np.array([260.0, 0.0, -5.0, np.nan], np.float32))
    assert z[0] == pytest.approx(1300 * 0.08 / 260)
    assert np.isnan(z[1:]).all()


def test_doffs_enters_depth():
    calib = StereoCalibration(**{**GOOD, "doffs_px": 10.0})
    assert calib.depth_from_disparity(np.array([94.0], np.float32))[0] == pytest.approx(1300 * 0.08 / 104)
    assert calib.disparity_from_depth(1.0) == pytest.approx(104 - 10)


@pytest.mark.parametrize("field, value", [("fx", 0.0), ("baseline_m", -0.1), ("width", 0), ("height", -3)])
def test_non_positive_field_is_named(field, value):
    with pytest.raises(BadInput, match=field):
        parse_calibration({**GOOD, field: value})


@pytest.mark.parametrize("field", ["fx", "baseline_m", "cx", "width"])
def test_missing_field_is_named(field):
    data = dict(GOOD)
    del data[field]
    with pytest.raises(BadInput, match=field):
        parse_calibration(data)


def test_unreadable_calibration(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text("{not json")
    with pytest.raises(BadInput, match="not valid JSON"):
        load_calibration(path)
    with pytest.raises(BadInput, match="does not exist"):
        load_calibration(tmp_path / "missing.json")
    with pytest.raises(BadInput, match="JSON object"):
        parse_calibration([1, 2])


def test_scaled_keeps_pixel_centres():
    half = StereoCalibration(**GOOD).scaled(0.5)
    assert (half.width, half.height, half.fx) == (720, 540, 650.0)
    assert half.cx == pytest.approx(359.5)


def test_unrectified_calibration_rectifies_a_synthetic_rig():
    k = [[800.0, 0, 320.0], [0, 800.0, 240.0], [0, 0, 1]]
    angle = np.radians(2.0)
    rot = cv2.Rodrigues(np.array([0.0, angle, 0.0]))[0]
    raw = {"rectified": False, "width": 640, "height": 480, "K1": k, "D1": [0, 0, 0, 0, 0], "K2": k,
           "D2": [0, 0, 0, 0, 0], "R": rot.tolist(), "T": [-0.06, 0.0, 0.0]}
    rect = parse_calibration(raw)
    assert isinstance(rect, Rectifier)
    assert rect.calibration.baseline_m == pytest.approx(0.06, rel=1e-3)
    left = np.zeros((480, 640, 3), np.uint8)
    a, b = rect.rectify(left, left)
    assert a.shape == b.shape == left.shape


def test_unrectified_with_bad_matrix_is_named():
    with pytest.raises(BadInput, match="K1"):
        parse_calibration({"rectified": False, "width": 10, "height": 10, "K1": [[1, 0], [0, 1]], "D1": [],
                           "K2": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "D2": [], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                           "T": [0.1, 0, 0]})
