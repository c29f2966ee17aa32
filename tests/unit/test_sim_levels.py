"""The wider world's levels: the old levels' seeds unchanged, each new level's nuisances, ground truth on
the new geometry (leaves, pots, trays, benches, labels), determinism, and the CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from services.cli import main as cli_main
from services.sim.plant import (
    WIDE_DIFFICULTIES,
    PlantWorld,
    generate_world,
    leaf_half_width_m,
    leaf_local_m,
    sample_world,
)
from services.sim.render import camera_for_world
from services.sim.scenes import DEFAULT_CALIBRATION, GeneratedScene, generate_scene

SMALL = DEFAULT_CALIBRATION.scaled(0.5)
FIELDS = ("left_bgr", "right_bgr", "depth_m", "labels", "stem_mask", "normals", "edge_mm", "midrib_mm")
SEEDS = range(31, 37)

# The old levels' scenes as statistics per field (mean, std over finite values) and pixels per label,
# written by `_signature` at e666be2, whose renders still matched the sha256 digests taken before the
# wider levels were added (on CI's machine). Not a digest of the bytes any more: those differ between
# CPUs of this machine kind (numpy's and OpenCV's SIMD paths round differently: three of nine digests
# failed on an AVX-512 machine, same code and wheels), while a change to the generator's old levels
# (another random draw, another default) renders another scene, whose statistics move by far more
# than the tolerances below (`test_the_signature_tells_another_scene_apart`).
OLD_SIGNATURES = json.loads((Path(__file__).parent.parent / "support" / "old_level_signatures.json").read_text())
FIELD_REL_TOL = 2e-3  # of a field's mean and std (rounding moves a handful of pixels by a few levels)
LABEL_PX_TOL = 0.005  # of a label's pixel count, at least 20 px (an outline pixel flipping)


def _signature(scene: GeneratedScene) -> dict[str, object]:
    sig: dict[str, object] = {}
    for name in FIELDS:
        a = getattr(scene.pair, name).astype(np.float64)
        a = a[np.isfinite(a)]
        sig[name] = (round(float(a.mean()), 6), round(float(a.std()), 6))
    sig["label_px"] = np.bincount(scene.pair.labels.ravel()).tolist()
    return sig


@pytest.mark.parametrize("case", sorted(OLD_SIGNATURES))
def test_old_levels_render_the_scenes_they_always_did(case: str) -> None:
    level, seed, scale = case.split("-")
    calib = DEFAULT_CALIBRATION if float(scale) == 1.0 else DEFAULT_CALIBRATION.scaled(float(scale))
    got, want = _signature(generate_scene(int(seed), level, calib)), OLD_SIGNATURES[case]
    for name in FIELDS:
        assert got[name] == pytest.approx(want[name], rel=FIELD_REL_TOL, abs=1e-4), name
    got_px, want_px = np.asarray(got["label_px"]), np.asarray(want["label_px"])
    assert got_px.shape == want_px.shape  # the same leaves
    assert np.all(np.abs(got_px - want_px) <= np.maximum(20, LABEL_PX_TOL * want_px)), (got_px, want_px)


def _digest(scene: GeneratedScene) -> str:
    d = hashlib.sha256()
    for name in FIELDS:
        d.update(getattr(scene.pair, name).tobytes())
    return d.hexdigest()


def test_the_signature_tells_another_scene_apart() -> None:
    """The tolerances are tight enough that the neighbouring seed fails them."""
    want = OLD_SIGNATURES["easy-11-0.5"]
    got = _signature(generate_scene(12, "easy", SMALL))
    close = [name for name in FIELDS if got[name] == pytest.approx(want[name], rel=FIELD_REL_TOL, abs=1e-4)]
    assert len(close) < len(FIELDS) - 3, close


@pytest.fixture(scope="module")
def wide_scenes() -> dict[str, GeneratedScene]:
    return {level: generate_scene(40 + i, level, SMALL) for i, level in enumerate(WIDE_DIFFICULTIES)}


def _tilt_deg(world: PlantWorld) -> float:
    axis = camera_for_world(world).rotation[:, 2]
    return float(np.degrees(np.arccos(-axis[2] / np.linalg.norm(axis))))


def test_new_levels_are_deterministic_and_their_own(wide_scenes: dict[str, GeneratedScene]) -> None:
    for level, scene in wide_scenes.items():
        again = generate_scene(scene.world.seed, level, SMALL)
        assert _digest(again) == _digest(scene), level
    assert generate_world(5, "tilted").leaves != generate_world(5, "tilted_nopose").leaves
    assert generate_world(5, "wild").leaves != generate_world(6, "wild").leaves


def test_compound_scenes_have_small_narrow_serrated_leaflets(wide_scenes: dict[str, GeneratedScene]) -> None:
    for seed in SEEDS:
        world = generate_world(seed, "compound")
        leaflets = [leaf for leaf in world.leaves if leaf.compound_parent is not None]
        assert len(leaflets) >= 0.6 * len(world.leaves)
        narrow = [leaf for leaf in leaflets if 2 * leaf.half_width_m <= 0.020]
        assert narrow and min(2 * leaf.half_width_m for leaf in leaflets) >= 0.015 - 1e-9
        assert all(leaf.teeth > 0 and leaf.serration >= 0.12 for leaf in leaflets)
        assert world.extra["range_m"] <= 0.35
    scene = wide_scenes["compound"]
    narrow_ids = {leaf.instance_id for leaf in scene.world.leaves
                  if leaf.compound_parent is not None and 2 * leaf.half_width_m <= 0.020}
    visible = narrow_ids & {int(i) for i in np.unique(scene.pair.labels)}
    assert visible
    # The distance to the true outline inside a 15–20 mm leaflet never exceeds its half-width.
    for leaf_id in visible:
        half = next(leaf.half_width_m for leaf in scene.world.leaves if leaf.instance_id == leaf_id)
        assert np.nanmax(scene.pair.edge_mm[scene.pair.labels == leaf_id]) <= 1000 * half * 1.2


def _overhang_heights_m(world: PlantWorld, spacing_m: float = 0.002) -> np.ndarray:
    """Heights of neighbours' leaf points over the target's leaf points in the same 3 mm XY cell."""
    pts = sample_world(world, spacing_m)
    plant_of = {leaf.instance_id: leaf.plant for leaf in world.leaves}
    owner = np.array([plant_of.get(int(i), -1) for i in pts.instance])
    cell = np.floor(pts.xyz[:, :2] / 0.003).astype(np.int64)
    key = cell[:, 0] * 100_000 + cell[:, 1]
    own, other = owner == 0, owner > 0
    top_own: dict[int, float] = {}
    for k, z in zip(key[own].tolist(), pts.xyz[own, 2].tolist(), strict=True):
        top_own[k] = max(z, top_own.get(k, -1.0))
    return np.array([z - top_own[k] for k, z in zip(key[other].tolist(), pts.xyz[other, 2].tolist(), strict=True)
                     if k in top_own])


def test_crowded_scenes_have_neighbour_plants_overhanging_the_target() -> None:
    found = 0
    for seed in SEEDS:
        world = generate_world(seed, "crowded")
        assert len(world.pots) >= 1  # the target's pot and at least one neighbour's
        assert {leaf.plant for leaf in world.leaves} >= {0, 1}
        for pot in world.pots:  # whole plants: a stem rising from the middle of each neighbour's pot
            assert any(t.plant == pot.plant and np.allclose(t.start_m, pot.centre_m) for t in world.tubes)
            assert np.hypot(*pot.centre_m[:2]) > world.pot_radius_m + pot.radius_m
        heights = _overhang_heights_m(world)
        found += bool(((heights >= 0.05) & (heights <= 0.15)).any())
    assert found >= len(SEEDS) - 1


def test_tilted_levels_with_and_without_a_reported_pose(wide_scenes: dict[str, GeneratedScene]) -> None:
    for seed in SEEDS:
        for level, reported in (("tilted", True), ("tilted_nopose", False)):
            world = generate_world(seed, level)
            tilt = _tilt_deg(world)
            assert 3.0 - 1e-6 <= tilt <= 10.0 + 1e-6 and tilt == pytest.approx(world.extra["tilt_deg"], abs=1e-4)
            assert world.pose_reported is reported
            # The gantry still centres the plant: the optical axis meets the canopy near the stem.
            cam = camera_for_world(world)
            axis = cam.rotation[:, 2]
            t = (cam.centre_m[2] - world.tubes[0].end_m[2] / 2) / -axis[2]
            assert np.hypot(*(cam.centre_m + t * axis)[:2]) < 0.06
    assert wide_scenes["tilted_nopose"].camera_pose is None
    pose = wide_scenes["tilted"].camera_pose
    assert pose is not None
    np.testing.assert_allclose(pose.rotation(), camera_for_world(wide_scenes["tilted"].world).rotation, atol=1e-5)


def test_range_spans_close_and_far() -> None:
    ranges = [generate_world(seed, "wild").extra["range_m"] for seed in range(40)]
    assert min(ranges) < 0.28 and max(ranges) > 0.47
    assert all(0.25 <= r <= 0.5 for r in ranges)


def test_backgrounds_bring_their_solids_and_labels() -> None:
    seen: set[str] = set()
    for seed in range(30):
        world = generate_world(seed, "wild")
        seen.add(world.background)
        kinds = {box.kind for box in world.solids}
        assert ("tray_rim" in kinds) == (world.background == "seedling_tray")
        assert ("bench" in kinds) == (world.background == "bench") == (world.floor_z_m is not None)
        for label in world.labels:
            card = world.solids[label.card_index]
            assert card.kind == "label" and label.text
            assert any(b.kind == "label" and b.max_m[2] <= card.min_m[2] + 1e-9 and b is not card for b in world.solids)
        for box in world.solids:
            assert all(lo < hi for lo, hi in zip(box.min_m, box.max_m, strict=True))
    assert seen == {"soil", "seedling_tray", "wood", "bench"}


def test_leaf_colours_range_from_yellow_green_to_dark_and_purple() -> None:
    colours = np.array([leaf.colour_bgr for seed in range(12) for leaf in generate_world(seed, "wild").leaves])
    b, g, r = colours.T
    assert ((r > 0.8 * g) & (g > 140)).any()  # yellow-green
    assert (g < 85).any()  # dark green
    assert ((b > g) & (r > g)).any()  # purple-tinged


def test_ground_truth_lies_on_the_true_geometry(wide_scenes: dict[str, GeneratedScene]) -> None:
    """Leaf pixels: their 3D point is on that leaf's surface, midrib and outline distances agree with the
    leaf's own outline. Other pixels with a nearer solid: on a box face, unlabelled."""
    for level, scene in wide_scenes.items():
        pair, world = scene.pair, scene.world
        cam = camera_for_world(world)
        world_xyz = pair.points_cam_m.reshape(-1, 3).astype(np.float64) @ cam.rotation.T.astype(np.float64) + cam.centre_m
        labels = pair.labels.ravel()
        np.testing.assert_array_equal(pair.points_cam_m[..., 2], pair.depth_m)
        np.testing.assert_allclose(np.linalg.norm(pair.normals, axis=-1), 1.0, atol=1e-3)
        rng = np.random.default_rng(0)
        for leaf in world.leaves:
            idx = np.nonzero(labels == leaf.instance_id)[0]
            if len(idx) < 50:
                continue
            idx = rng.choice(idx, size=min(len(idx), 400), replace=False)
            local = leaf_local_m(leaf, world_xyz[idx])
            x, y = local[:, 0], local[:, 1]
            surface_z = -leaf.droop_per_m * x * x + leaf.cup_per_m * y * y
            assert np.percentile(np.abs(local[:, 2] - surface_z), 95) < 0.0005, level
            np.testing.assert_allclose(pair.midrib_mm.ravel()[idx], 1000 * np.abs(y), atol=0.6)
            xs = np.linspace(0.0, leaf.length_m, 3000)
            half = leaf_half_width_m(leaf, xs)
            outline = np.concatenate([np.stack([xs, half], 1), np.stack([xs, -half], 1)])
            true_edge = np.sqrt(((local[:, None, :2] - outline[None]) ** 2).sum(-1)).min(1) * 1000
            gt_edge = pair.edge_mm.ravel()[idx]
            # The edge raster is the leaf's sample grid (render.world_points' spacing): GT may sit up to
            # about one grid step off the exact distance, never millimetres.
            spacing_mm = 1000 * 0.7 * max(float(cam.centre_m[2]) - (leaf.base_m[2] + 0.6 * leaf.length_m), 0.08) / scene.calibration.fx
            assert np.percentile(np.abs(gt_edge - true_edge), 95) < 1.5 * spacing_mm + 0.1, level
        box_hit = np.zeros(len(labels), bool)
        for box in world.solids:
            lo, hi = np.asarray(box.min_m) - 2e-4, np.asarray(box.max_m) + 2e-4
            box_hit |= ((world_xyz >= lo) & (world_xyz <= hi)).all(axis=1)
        assert not (box_hit & (labels > 0)).any()
        assert not (box_hit & pair.stem_mask.ravel()).any()
        if world.background in ("seedling_tray", "bench") or world.labels:
            assert box_hit.sum() > 100, level


def test_cli_writes_a_new_level_scene(tmp_path, capsys) -> None:
    assert cli_main(["sim", "scenes", "--n", "1", "--seed", "7", "--difficulty", "tilted_nopose",
                     "--out", str(tmp_path)]) == 0
    folder = tmp_path / "scene_00007"
    world = json.loads((folder / "world.json").read_text())
    assert world["difficulty"] == "tilted_nopose" and world["camera_pose_reported"] is False
    assert 3.0 <= world["nuisances"]["tilt_deg"] <= 10.0
    assert (folder / "left.png").exists() and (folder / "gt.npz").exists()
    assert "tilted_nopose" in capsys.readouterr().out
