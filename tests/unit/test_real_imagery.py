"""A real pair from the paper authors' gantry (tomato seedlings in a tray beside a QR label on wood):
plausible leaves and a grasp planned on one of them. No ground truth exists for this pair, so this
is a smoke test on imagery nobody here rendered, not an accuracy test (BENCHMARKS has its timing)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.middlebury import DATA_DIR
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from services.perception.pipeline import Perception
from shared.scene_folders import load_stereo_input

REX = DATA_DIR / "rex_tomato_pair1"

pytestmark = pytest.mark.skipif(
    not REX.is_dir(), reason=f"the real tomato pair is not at {REX} (the shared data folder is absent)"
)


def test_leaves_and_a_grasp_on_a_leaf_of_the_real_tomato_pair() -> None:
    stereo = load_stereo_input(REX / "left.png", REX / "right.png", REX / "calib.json")
    scene = Perception().perceive(stereo.left_bgr, stereo.right_bgr, stereo.calibration, scene_id="rex_tomato_pair1")
    # Several seedlings' leaves at the close range ORB matches give (about 0.33–0.42 m).
    leaves = [leaf for leaf in scene.leaves if leaf.area_cm2 >= 1.0]
    assert len(leaves) >= 4
    for leaf in leaves:
        assert 0.2 < leaf.centroid_m[2] < 0.6
        assert leaf.area_cm2 < 60.0  # seedling leaflets, not the tray or the wooden bench
    plan = GraspPlanner(GraspConfig(mode="geometric")).plan(scene).plan
    assert plan.status == "ok" and plan.grasp is not None
    u, v = (int(round(c)) for c in plan.grasp.pixel)
    assert scene.labels[v, u] == plan.leaf_id  # on the chosen leaf
    # Green lamina under the point (BGR: green the largest channel), not soil, tray or label.
    b, g, r = (float(c) for c in np.median(stereo.left_bgr[v - 3 : v + 4, u - 3 : u + 4].reshape(-1, 3), axis=0))
    assert g > r and g > b
    assert 0.2 < plan.grasp.point_m[2] < 0.6
