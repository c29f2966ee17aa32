"""The sim camera's render cache: a render through it is the render without it, bit for bit, and a
read-ahead of the next plant makes that plant's view a cache hit."""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from services.sim.greenhouse import Greenhouse, GreenhouseConfig
from services.sim.plant import generate_world
from services.sim.render import (
    CameraExtrinsics,
    RenderedPair,
    WorldRenderCache,
    camera_for_world,
    render_pair,
)
from services.sim.scenes import DEFAULT_CALIBRATION
from shared.machine import kinematics as kin
from shared.machine.limits import MachinePose

SMALL = DEFAULT_CALIBRATION.scaled(0.25)
FIELDS = ("left_bgr", "right_bgr", "depth_m", "labels", "stem_mask", "normals", "edge_mm", "midrib_mm", "points_cam_m")


def _same(a: RenderedPair, b: RenderedPair) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=True), name


def _moved(cam: CameraExtrinsics, dx_m: float, dz_m: float) -> CameraExtrinsics:
    return CameraExtrinsics(cam.rotation, (cam.centre_m + np.array([dx_m, 0.0, dz_m], np.float32)).astype(np.float32))


# medium: the original path; crowded: furniture (pots, solids, labels); wild: highlights and leaf shadows
@pytest.mark.parametrize("level", ["medium", "crowded", "wild"])
def test_a_cached_render_is_the_uncached_render(level: str) -> None:
    world = generate_world(73, level)
    cache = WorldRenderCache(world)
    cam = camera_for_world(world)
    # same height (surface layers reused), another height (resampled), then the first pose again
    for pose in (cam, _moved(cam, 0.01, 0.0), _moved(cam, 0.0, 0.03), cam):
        _same(render_pair(world, SMALL, pose, cache=cache), render_pair(world, SMALL, pose))


def test_a_repeated_pose_is_the_same_read_only_pair_and_a_cache_keeps_to_its_world() -> None:
    world = generate_world(74, "easy")
    cache = WorldRenderCache(world)
    first = render_pair(world, SMALL, cache=cache)
    assert render_pair(world, SMALL, cache=cache) is first
    assert not first.left_bgr.flags.writeable
    with pytest.raises(ValueError, match="only the world it was made for"):
        render_pair(generate_world(75, "easy"), SMALL, cache=cache)


def _imaging_pose(greenhouse: Greenhouse, plant_id: str, height_m: float) -> MachinePose:
    """As motion's job runner computes it, each axis then as the controller reports it (3 decimals)."""
    plant = greenhouse.plant(plant_id)
    pose = kin.imaging_pose(greenhouse.motion_calibration, plant.x_m, plant.y_m, plant.z_m, height_m)
    return MachinePose(*(float(f"{v:.3f}") for v in (pose.x_mm, pose.y_mm, pose.z_mm)))


def test_a_read_ahead_of_the_next_plant_is_the_view_a_job_then_takes() -> None:
    greenhouse = Greenhouse(GreenhouseConfig(calibration=SMALL, difficulty="mixed"))
    first = greenhouse.render(_imaging_pose(greenhouse, "A01", 0.5))
    nxt = greenhouse.next_plant(first.plant)
    assert nxt is not None and nxt.plant_id == "A02"
    predicted = greenhouse.pose_over(first.machine, first.plant, nxt)
    assert predicted == _imaging_pose(greenhouse, "A02", 0.5)
    assert greenhouse.warm(predicted).plant_id == "A02"
    ready = greenhouse.render_cache(nxt)._last
    assert ready is not None
    view = greenhouse.render(_imaging_pose(greenhouse, "A02", 0.5))
    assert view.plant.plant_id == "A02" and view.pair is ready[1]  # the read-ahead's pair, not a new render
    fresh = render_pair(nxt.world, SMALL, greenhouse.extrinsics(view.camera_pose_g, nxt))
    _same(view.pair, fresh)
    last = greenhouse.plants()[-1]
    assert greenhouse.next_plant(last) is None


def test_the_twin_reads_the_next_plant_ahead_in_another_process_and_its_next_view_is_that_pair(tmp_path) -> None:
    from services.sim.app import SimTwin
    from services.sim.config import SimSettings
    from tests.support.wait import wait_for

    settings = SimSettings(data_dir=tmp_path, homing_duration_s=0.05, render_scale=0.25, read_ahead=True)
    with SimTwin(settings) as twin:
        first = twin.render_current()  # the gantry at home: the plant nearest it
        nxt = twin.greenhouse.next_plant(first.plant)
        assert nxt is not None
        cache = twin.greenhouse.render_cache(nxt)
        wait_for(lambda: cache._last is not None, 120.0, f"the read-ahead of {nxt.plant_id}")
        assert twin.read_ahead is not None and not twin.read_ahead.busy
        predicted = twin.greenhouse.pose_over(first.machine, first.plant, nxt)
        view = twin.greenhouse.render(predicted)
        assert view.plant.plant_id == nxt.plant_id
        assert cache._last is not None and view.pair is cache._last[1]  # the worker's pair, not a new render
        # ... and bit for bit what this process renders of that world from that pose
        _same(view.pair, render_pair(nxt.world, twin.greenhouse.calibration,
                                     twin.greenhouse.extrinsics(view.camera_pose_g, nxt)))


def _send(ser: serial.Serial, line: str) -> None:
    """One line to the controller, and its `ok` (status and banner lines skipped)."""
    ser.write(line.encode() + b"\n")
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        reply = ser.readline().strip()
        if reply == b"ok":
            return
        assert not reply.startswith((b"error", b"ALARM")), (line, reply)
    raise AssertionError(f"no ok for {line!r}")


def test_the_start_a_bed_reset_and_a_move_to_a_plant_read_its_view_ahead_and_the_capture_there_is_that_pair(
        tmp_path) -> None:
    from services.sim.app import SimTwin
    from services.sim.config import SimSettings
    from tests.support.wait import wait_for

    settings = SimSettings(data_dir=tmp_path, homing_duration_s=0.05, render_scale=0.25, imaging_height_m=0.5)
    with SimTwin(settings) as twin, serial.Serial(twin.gantry.port, timeout=0.1) as ser:
        gh, read_ahead = twin.greenhouse, twin.read_ahead
        assert read_ahead is not None

        def first_view_ready() -> bool:  # the bed's first plant from the imaging height
            return gh.render_cache(gh.plant("A01")).has_pose(gh.calibration, _extrinsics(gh, _imaging_pose(gh, "A01", 0.5)))

        wait_for(first_view_ready, 120.0, "the read-ahead of A01 at the twin's start")
        old_world = gh.plant("A01").world
        twin.reset(bed_seed=11)  # new plants: their first view is read ahead again
        assert gh.plant("A01").world is not old_world and not first_view_ready()
        wait_for(first_view_ready, 120.0, "the read-ahead of the new A01 after the reset")
        _send(ser, "$H")  # a job starts by homing (the view is ready: nothing more to render)
        # a move the controller accepts, to another plant's imaging pose: read ahead while it travels
        target = _imaging_pose(gh, "A03", 0.5)
        _send(ser, f"G90 G1 X{target.x_mm:.3f} Y{target.y_mm:.3f} Z{target.z_mm:.3f} F30000")
        third = gh.plant("A03")
        wait_for(lambda: gh.render_cache(third).has_pose(gh.calibration, _extrinsics(gh, target)), 120.0,
                 "the read-ahead of A03 on the move there")
        ready = gh.render_cache(third)._last
        wait_for(lambda: twin.gantry.state.value == "Idle", 30.0, "the move's end")
        view = twin.render_current()
        assert view.plant.plant_id == "A03" and ready is not None and view.pair is ready[1]
        # the grasp's moves over the plant just imaged, and moves to other heights, are not imaging moves
        def axes(pose: MachinePose) -> dict[str, float]:
            return {"X": pose.x_mm, "Y": pose.y_mm, "Z": pose.z_mm, "A": 0.0}

        nxt = _imaging_pose(gh, "A04", 0.5)
        assert read_ahead.imaging_view(axes(nxt)) == (gh.plant("A04"), nxt)
        assert read_ahead.imaging_view(axes(_imaging_pose(gh, "A04", 0.3))) is None
        # ... nor the segments a path to A04 is streamed in (the imaging height, off its centre or
        # with the wrist still turning): rendering those would take the worker and the cache's last pair
        for segment in (axes(MachinePose(nxt.x_mm - 60.0, nxt.y_mm + 7.0, nxt.z_mm)), {**axes(nxt), "A": -3.9}):
            assert gh.plant_in_view(gh.camera_pose_g(MachinePose.from_axes(segment))).plant_id == "A04"
            assert read_ahead.imaging_view(segment) is None
        assert read_ahead.imaging_view(axes(MachinePose(target.x_mm + 20.0, target.y_mm, target.z_mm))) is None


def _extrinsics(gh: Greenhouse, machine: MachinePose) -> CameraExtrinsics:
    cam_g = gh.camera_pose_g(machine)
    return gh.extrinsics(cam_g, gh.plant_in_view(cam_g))
