"""The sim camera's fast paths give the pairs the plain computations gave, bit for bit: every level's
pair (all nine fields, through a render cache and after a move) against digests of main's renderer
before the fast paths (19d243f), and the numerical facts the fast paths rest on, each against the
plain computation it replaces."""

from __future__ import annotations

import hashlib
import pickle

import cv2
import numpy as np
import pytest

from services.sim import render as R
from services.sim.plant import ALL_DIFFICULTIES, generate_world
from services.sim.render import CameraExtrinsics, WorldRenderCache, camera_for_world, render_pair
from services.sim.scenes import DEFAULT_CALIBRATION

FIELDS = ("left_bgr", "right_bgr", "depth_m", "labels", "stem_mask", "normals", "edge_mm", "midrib_mm", "points_cam_m")
SMALL = DEFAULT_CALIBRATION.scaled(0.25)

# sha256 over FIELDS of the second of two cached renders (the imaging pose, then 15 mm / -10 mm off
# it), rendered by main's code at 19d243f, before the fast paths.
DIGESTS = {
    ("easy", 500): "85678bf958e6dbb191e5a586ba1f2c696c0e55330356b204475ef3f7a131dc7b",
    ("medium", 501): "81863866183884fe76919447b6abecb9a61e8e117cabf87033a3663ed2ab1531",
    ("hard", 502): "cc32920f4bc3a4e5b22cc3c96eef593b1ba49b2de7ce708f1f54b42e33e680ff",
    ("dense", 503): "b3125c35340a3a6dcbed93cde87512911603b3d0b6aa90e044e0a5794e21675c",
    ("compound", 504): "e57e8f6d0dfec9044be0bde04b90bbf7cf85cd3c0c2b4c562dd42d665602e75a",
    ("crowded", 505): "74ccb48e1947e4d4276fac5b1469573a6b3d03654314ef645a20de6d2ab90a27",
    ("tilted", 506): "0f145c07d7b087cb0b188676d9d12c019fa974c1a2348c5e8cd87058b2dd93c1",
    ("tilted_nopose", 507): "6c6516233aeb399eaaf750bafc0c78585472ee7a92c668e20c574696f420419a",
    ("wild", 508): "8b3f14597e24c2f4f9f94183f233d9ac90fb18e0f26f77e4aafbac6c840040d2",
}


@pytest.mark.parametrize(("level", "seed"), sorted(DIGESTS))
def test_every_level_renders_the_pair_the_plain_renderer_did(level: str, seed: int) -> None:
    assert {level for level, _ in DIGESTS} == set(ALL_DIFFICULTIES)
    world = generate_world(seed, level)
    cam = camera_for_world(world)
    moved = CameraExtrinsics(cam.rotation, (cam.centre_m + np.array([0.015, -0.01, 0.0], np.float32)).astype(np.float32))
    cache = WorldRenderCache(world)
    render_pair(world, SMALL, cam, cache=cache)
    pair = render_pair(world, SMALL, moved, cache=cache)
    digest = hashlib.sha256()
    for name in FIELDS:
        array = getattr(pair, name)
        assert not array.flags.writeable, name  # late fields of a cached pair are read-only too
        digest.update(np.ascontiguousarray(array).tobytes())
    assert digest.hexdigest() == DIGESTS[(level, seed)]


@pytest.mark.parametrize("cells", [16, 64, 128, 256, 512, 1024])
def test_a_cropped_resize_is_the_whole_resize_there(cells: int) -> None:
    rng = np.random.default_rng(cells)
    grid = rng.standard_normal((cells, cells)).astype(np.float32)
    modes = [cv2.INTER_CUBIC] + ([cv2.INTER_LINEAR] if cells == 512 else [])  # specks and shadows: 512, linear
    for interpolation in modes:
        whole = cv2.resize(grid, (R._GROUND_RES, R._GROUND_RES), interpolation=interpolation)
        boxes = [(0, R._GROUND_RES, 0, R._GROUND_RES), (0, 37, 2011, R._GROUND_RES)]
        for _ in range(12):
            x0, y0 = (int(v) for v in rng.integers(0, R._GROUND_RES - 8, 2))
            boxes.append((x0, int(rng.integers(x0 + 1, R._GROUND_RES + 1)), y0, int(rng.integers(y0 + 1, R._GROUND_RES + 1))))
        for x0, x1, y0, y1 in boxes:
            assert np.array_equal(R._resize_region(grid, (x0, x1, y0, y1), interpolation), whole[y0:y1, x0:x1])


@pytest.mark.parametrize(("seed", "level"), [(3, "easy"), (4, "easy"), (5, "medium")])
def test_lazily_built_ground_textures_are_the_whole_ones_where_looked_up(seed: int, level: str) -> None:
    world = generate_world(seed, level)
    whole = R._GroundTextures(world)
    whole.cover_all()
    lazy = R._GroundTextures(world)
    rng = np.random.default_rng(seed)
    for _ in range(3):  # a look-up, then others beyond the box built so far
        x, y = rng.uniform(0, R._GROUND_RES - 200, 2)
        mx = np.array([[x, x + 150.5]], np.float32)
        my = np.array([[y, y + 99.25]], np.float32)
        lazy.cover([(mx, my)])
        for index in range(6):
            for border in (cv2.BORDER_REFLECT, cv2.BORDER_CONSTANT):
                plain = cv2.remap(whole.planes[index], mx, my, cv2.INTER_LINEAR, borderMode=border)
                assert np.array_equal(lazy.sample(range(index, index + 1), mx, my, border)[0], plain)
    assert lazy.box is not None and lazy.box != (0, R._GROUND_RES, 0, R._GROUND_RES)
    outside = np.array([[-3.0, 10.0]], np.float32)
    lazy.cover([(outside, outside)])  # border reflection may read anywhere: the whole grid
    assert lazy.box == (0, R._GROUND_RES, 0, R._GROUND_RES)


def test_per_plane_look_ups_and_blur_are_the_bgr_ones() -> None:
    rng = np.random.default_rng(7)
    image = (rng.random((300, 400, 3)) * 255).astype(np.float32)
    mx = (rng.random((120, 160)) * 420 - 10).astype(np.float32)
    my = (rng.random((120, 160)) * 320 - 10).astype(np.float32)
    planes = R._as_planes(tuple(np.ascontiguousarray(image[..., c]) for c in range(3)))
    for border in (cv2.BORDER_REFLECT, cv2.BORDER_CONSTANT):
        bgr = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=border)
        assert np.array_equal(R._sample_planes(planes, mx, my, border), bgr)
    for sigma in (0.4, 0.6, 1.1):
        bgr = cv2.GaussianBlur(image, (0, 0), sigma)
        assert np.array_equal(cv2.merge([cv2.GaussianBlur(p, (0, 0), sigma) for p in planes]), bgr)


def test_sensor_noise_is_numpys_normal_and_leaves_the_stream_where_it_did() -> None:
    plain_rng, fast_rng = np.random.default_rng(11), np.random.default_rng(11)
    plain = plain_rng.normal(0.0, 2.5, (150, 70, 3)).astype(np.float32)
    assert np.array_equal(R._normal_f32(fast_rng, 2.5, (150, 70, 3)), plain)
    assert fast_rng.uniform() == plain_rng.uniform()


def test_an_uncached_pair_forms_every_field_and_a_cached_one_only_when_asked() -> None:
    world = generate_world(12, "easy")
    own = render_pair(world, SMALL)
    assert own._later is None and own.normals.flags.writeable
    cache = WorldRenderCache(world)
    pair = render_pair(world, SMALL, cache=cache)
    assert pair._later is not None
    for name in FIELDS:
        assert np.array_equal(getattr(pair, name), getattr(own, name), equal_nan=True), name
    assert pair._later is None
    again = pickle.loads(pickle.dumps(render_pair(world, SMALL, camera_for_world(world), cache=WorldRenderCache(world))))
    for name in FIELDS:
        assert np.array_equal(getattr(again, name), getattr(own, name), equal_nan=True), name
        assert not getattr(again, name).flags.writeable, name
