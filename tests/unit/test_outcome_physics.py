"""Outcome physics in the greenhouse: held on a leaf's interior, miss off it, edge at its margin,
a stem reported — all from the plants' true geometry through the one grasp physics; and the same
decisions through the servo emulator on a pty."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig
from services.motion.gripper import GripOutcome
from services.sim.grasp_physics import EndEffector, Surfaces, WorldPart, check_grasp, surfaces_of_world
from services.sim.greenhouse import Greenhouse, GreenhouseConfig, SimPlant
from services.sim.outcome import GraspWorld, WorldXM430, find_target, tool_pose_local
from shared.machine import kinematics as kin
from shared.machine.limits import MachinePose


@pytest.fixture(scope="module")
def greenhouse() -> Greenhouse:
    return Greenhouse(GreenhouseConfig(difficulty="mixed"))


@pytest.fixture(scope="module")
def plant_surfaces(greenhouse: Greenhouse) -> list[tuple[SimPlant, Surfaces]]:
    return [(p, surfaces_of_world(p.world)) for p in greenhouse.plants()[:4]]


def _decide(plant: SimPlant, surfaces: Surfaces, pose_local: np.ndarray, depth_m: float = 0.006):
    return check_grasp([WorldPart(surfaces, (0.0, 0.0, 0.0), plant.plant_id)], pose_local[:3, 3], pose_local[:3, 0],
                       lamina_height_m=depth_m)


def test_slot_on_a_leaf_interior_holds_it(plant_surfaces: list[tuple[SimPlant, Surfaces]]) -> None:
    ee = EndEffector()
    for plant, surfaces in plant_surfaces:
        target = find_target(plant, surfaces, "held")
        d = target.decision
        assert d.rule == "held", (plant.plant_id, d.reason)
        assert d.edge_mm is not None and d.edge_mm >= ee.edge_margin_mm
        assert d.gap_m == pytest.approx(ee.leaf_thickness_m + ee.pads_m)
        # The leaf is where the ground truth says: its true outline is far from the pinch.
        sel = surfaces.leaf_id == d.leaf_id
        nearest = np.linalg.norm(surfaces.leaf_xyz[sel] - np.asarray(target.surface_point_local_m), axis=1).argmin()
        assert surfaces.leaf_edge_mm[sel][nearest] >= 10.0


def test_slot_beside_the_leaf_or_fingers_too_high_is_a_miss(plant_surfaces: list[tuple[SimPlant, Surfaces]]) -> None:
    for plant, surfaces in plant_surfaces:
        air = find_target(plant, surfaces, "air")
        assert air.decision.rule == "miss" and air.decision.reason == "no leaf tissue between the fingers"
        held = find_target(plant, surfaces, "held")
        # Same spot, but the fingertips stop 25 mm above the leaf: nothing in the slot.
        above = tool_pose_local(np.asarray(held.surface_point_local_m), np.asarray(held.closing_dir_local), -0.025)
        d = _decide(plant, surfaces, above)
        assert held.decision.leaf_id not in d.leaves_in_slot and d.rule != "held"


def test_slot_at_a_leaf_edge_fails_edge(plant_surfaces: list[tuple[SimPlant, Surfaces]]) -> None:
    ee = EndEffector()
    for plant, surfaces in plant_surfaces:
        edge = find_target(plant, surfaces, "edge")
        d = edge.decision
        assert d.rule == "edge" and d.leaf_id is not None, d.reason
        assert d.edge_mm is not None and d.edge_mm < ee.edge_margin_mm
        # A smaller end effector (a 1 mm array, no error, no tissue) would still refuse the very margin.
        lax = replace(ee, needle_array_mm=1.0, positioning_error_mm=0.0, pinch_tissue_mm=0.0)
        d2 = check_grasp([WorldPart(surfaces)], edge.tool_pose_local()[:3, 3], edge.closing_dir_local, lax)
        assert d2.rule == "edge" or d2.edge_mm is not None and d2.edge_mm >= lax.edge_margin_mm


def test_stem_in_the_slot_is_reported(plant_surfaces: list[tuple[SimPlant, Surfaces]]) -> None:
    plant, surfaces = plant_surfaces[0]
    stem = find_target(plant, surfaces, "stem")
    d = stem.decision
    assert d.rule == "stem" and "stem in the slot" in d.reason
    assert d.gap_m is not None and d.gap_m >= 2 * float(surfaces.tube_radius_m.min())
    # Straight down onto the middle of the vertical main stem: the stem above the slot meets the
    # needle guide first.
    main = plant.world.tubes[0]
    mid = 0.5 * (np.asarray(main.start_m) + np.asarray(main.end_m))
    assert _decide(plant, surfaces, tool_pose_local(mid, np.array([1.0, 0.0, 0.0]), 0.0)).rule == "blocked"


def test_geometry_decides_not_chance(plant_surfaces: list[tuple[SimPlant, Surfaces]]) -> None:
    plant, surfaces = plant_surfaces[1]
    target = find_target(plant, surfaces, "held")
    pose = target.tool_pose_local()
    assert all(_decide(plant, surfaces, pose) == target.decision for _ in range(3))
    # Sampling the surface again gives the same points, so the same decision.
    assert _decide(plant, surfaces_of_world(plant.world), pose) == target.decision


@pytest.fixture
def servo_world(greenhouse: Greenhouse) -> Iterator[tuple[GraspWorld, WorldXM430, DynamixelGripper, dict[str, float]]]:
    position: dict[str, float] = {}
    world = GraspWorld(greenhouse, lambda: dict(position))
    world.warm()  # as the sim twin does at start: sampling on the servo's thread would delay its replies
    servo = WorldXM430(world, speed_ticks_per_s=20000).start()
    # The emulator answers from a Python thread that judges the close (the world's physics) and
    # shares two cores with the suite's CPU hog: give its status packets the emulator's time, not
    # a real servo's 50 ms (what is tested here is the outcome, not the wire's timing).
    gripper = DynamixelGripper(DynamixelGripperConfig(port=servo.port, reply_timeout_s=0.5))
    gripper.connect()
    yield world, servo, gripper, position
    gripper.close()
    servo.stop()


def _machine_for(greenhouse: Greenhouse, plant: SimPlant, pose_local: np.ndarray) -> MachinePose:
    cal = greenhouse.motion_calibration
    tool_point_g = pose_local[:3, 3] + plant.origin_m
    # The tool's closing axis as mounted is gantry +X at yaw 0; the wrist yaw turns it.
    closing = pose_local[:3, 0]
    yaw = float(np.degrees(np.arctan2(closing[1], closing[0])))
    machine = kin.machine_pose_for_tool(cal, tool_point_g, yaw)
    np.testing.assert_allclose(kin.tool_pose_in_gantry(cal, machine)[:3, 3], tool_point_g, atol=1e-9)
    return machine


def test_the_servo_stalls_on_a_leaf_and_closes_on_air(
    greenhouse: Greenhouse, servo_world: tuple[GraspWorld, WorldXM430, DynamixelGripper, dict[str, float]]
) -> None:
    world, _servo, gripper, position = servo_world
    plant = greenhouse.plant("A02")
    surfaces = world.surfaces_for(plant)
    held = find_target(plant, surfaces, "held")
    air = find_target(plant, surfaces, "air")
    gripper.open_fingers()
    position.clear()
    position.update(_machine_for(greenhouse, plant, held.tool_pose_local()).axes())
    result = gripper.close_fingers()
    assert result.outcome == GripOutcome.HELD
    assert 25 < result.shortfall_ticks < 200  # a leaf's thickness plus the pads
    gripper.open_fingers()
    position.clear()
    position.update(_machine_for(greenhouse, plant, air.tool_pose_local()).axes())
    assert gripper.close_fingers().outcome == GripOutcome.EMPTY
    gripper.open_fingers()
    attempts = world.attempts()
    assert [a.outcome for a in attempts] == ["held", "empty"]
    assert [a.rule for a in attempts] == ["held", "miss"]
    assert attempts[0].plant_id == "A02" and attempts[0].leaf_id == held.decision.leaf_id
    assert attempts[0].tool_point_plant_m == pytest.approx(tuple(held.tool_pose_local()[:3, 3]), abs=1e-6)
    assert attempts[1].reason == "no leaf tissue between the fingers"


def test_stem_stall_is_wider_than_a_leaf(
    greenhouse: Greenhouse, servo_world: tuple[GraspWorld, WorldXM430, DynamixelGripper, dict[str, float]]
) -> None:
    world, _servo, gripper, position = servo_world
    plant = greenhouse.plant("A01")
    pose = find_target(plant, world.surfaces_for(plant), "stem").tool_pose_local()
    position.update(_machine_for(greenhouse, plant, pose).axes())
    gripper.open_fingers()
    result = gripper.close_fingers()
    assert result.outcome == GripOutcome.HELD and result.shortfall_ticks > 200
    assert world.attempts()[-1].outcome == "stem"


def test_the_latch_is_cleared_when_the_fingers_open(greenhouse: Greenhouse) -> None:
    """A decision holds for one close; after opening, moving onto a leaf with the fingers shut
    and then opening never stalls on a phantom obstacle."""
    state = {"pos": 2900.0, "goal": 2900.0, "torque": True}
    world = GraspWorld(greenhouse, lambda: {"X": 0.0, "Y": 0.0, "Z": 0.0})
    world.bind_servo(lambda: (state["pos"], state["goal"], bool(state["torque"])))
    assert world.obstacle() is None
    state["goal"] = 1100.0  # close starts: judged once
    world.obstacle()
    world.obstacle()
    assert len(world.attempts()) == 1
    state["pos"] = 1100.0
    assert world.obstacle() is None  # at the goal: not closing any more
    state["goal"] = 2900.0
    assert world.obstacle() is None
    state.update(pos=2900.0, goal=1100.0)
    world.obstacle()
    assert len(world.attempts()) == 2


def test_ticks_map_to_the_gap() -> None:
    f = EndEffector()
    assert f.ticks_for_gap(0.0) == f.closed_ticks and f.ticks_for_gap(f.jaw_opening_m) == f.open_ticks
    assert f.ticks_for_gap(1.0) == f.open_ticks
    g = replace(f, open_ticks=1000, closed_ticks=3000)
    assert g.closing_sign == 1 and g.ticks_for_gap(g.jaw_opening_m / 2) == 2000


def test_the_servo_close_and_the_bench_judge_agree(
    greenhouse: Greenhouse, servo_world: tuple[GraspWorld, WorldXM430, DynamixelGripper, dict[str, float]]
) -> None:
    """Same world, same pose: the XM430 emulator's close and the physics judge decide alike (one code
    path), the judge reaching the pose from a camera-frame plan as motion does."""
    from bench.judge import PhysicsTruth, judge_physics

    world, _servo, gripper, position = servo_world
    plant = greenhouse.plant("A03")
    surfaces = world.surfaces_for(plant)
    rot = np.diag([1.0, -1.0, -1.0])  # looking straight down, as at the imaging pose
    centre = plant.origin_m + np.array([0.01, -0.02, 0.5])
    seen = set()
    for want in ("held", "edge", "air", "stem"):
        target = find_target(plant, surfaces, want)  # type: ignore[arg-type]
        pose = target.tool_pose_local()
        position.clear()
        position.update(_machine_for(greenhouse, plant, pose).axes())
        gripper.open_fingers()
        gripper.close_fingers()
        gripper.open_fingers()
        attempt = world.attempts()[-1]
        point_g = np.asarray(target.surface_point_local_m) + plant.origin_m
        parts = world.parts_near(float(point_g[0]), float(point_g[1]))
        physics = PhysicsTruth(parts, rot, centre, world.config.end_effector, {})
        closing = np.asarray(target.closing_dir_local)
        midrib_cam = rot.T @ np.array([closing[1], -closing[0], 0.0])
        verdict = judge_physics(physics, rot.T @ (point_g - centre), float(np.arctan2(midrib_cam[1], midrib_cam[0])))
        assert attempt.rule == (verdict.reason or "held") == target.decision.rule, (want, attempt.reason)
        assert attempt.reason == verdict.detail
        seen.add(attempt.rule)
    assert seen == {"held", "edge", "miss", "stem"}
