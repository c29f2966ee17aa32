"""What the grasp physics needs to judge a plan in a generated world: the world's surfaces, where
the camera was (the gantry knows its kinematics whether or not the pair reported a pose) and the end
effector. Used by the benchmarks' judge (`bench.judge`) and by the trainer's frozen simulated gate set
(`services.trainer.fleet_gate`): one verdict for a plan wherever it is judged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from services.sim.grasp_physics import EndEffector, GraspCheck, WorldPart, check_grasp, surfaces_of_world

if TYPE_CHECKING:
    from services.sim.scenes import GeneratedScene

    class _PixelPoints(Protocol):  # bench.judge.GroundTruth: the camera-frame point of every pixel
        points_m: np.ndarray

__all__ = ["PhysicsTruth", "physics_truth_from_scene"]


@dataclass
class PhysicsTruth:
    """What the physics judge needs of a scene: its world's surfaces, where the camera was (the
    gantry knows its kinematics whether or not the pair reported a pose), the end effector."""

    parts: list[WorldPart]
    camera_rotation: np.ndarray  # (3, 3) camera → world (z up)
    camera_centre_m: np.ndarray  # (3,)
    end_effector: EndEffector
    leaf_azimuth_rad: dict[int, float]  # each leaf's midrib direction, for the expert's yaw

    def to_world(self, point_cam_m: Sequence[float]) -> np.ndarray:
        result: np.ndarray = self.camera_rotation @ np.asarray(point_cam_m, np.float64) + self.camera_centre_m
        return result

    def tool_for_plan(self, point_cam_m: Sequence[float], leaf_axis_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(fingertip centre, closing direction) in the world, as motion executes a plan: the
        fingertips `grasp_depth_m` below the point along the true vertical, the fingers closing
        across the midrib seen from above (`shared.machine.kinematics.grasp_targets`)."""
        midrib = self.camera_rotation @ np.array([math.cos(leaf_axis_rad), math.sin(leaf_axis_rad), 0.0])
        if math.hypot(midrib[0], midrib[1]) < 1e-6:
            midrib = np.array([1.0, 0.0, 0.0])
        closing = np.array([-midrib[1], midrib[0], 0.0])
        tip = self.to_world(point_cam_m) - np.array([0.0, 0.0, self.end_effector.grasp_depth_m])
        return tip, closing

    def check_plan(self, point_cam_m: Sequence[float], leaf_axis_rad: float) -> GraspCheck:
        """The physics' verdict on a plan's point (camera frame) and midrib angle, executed as motion does."""
        tip, closing = self.tool_for_plan(point_cam_m, leaf_axis_rad)
        return check_grasp(self.parts, tip, closing, self.end_effector)

    def check_world(self, point_world_m: np.ndarray, closing: np.ndarray) -> GraspCheck:
        tip = np.asarray(point_world_m, np.float64) - np.array([0.0, 0.0, self.end_effector.grasp_depth_m])
        return check_grasp(self.parts, tip, closing, self.end_effector)

    def expert_accept(self, truth: _PixelPoints, leaf_id: int) -> Callable[[int, int], bool]:
        """For the expert search: the GT surface point at (x, y), fingers across the leaf's midrib."""
        az = self.leaf_azimuth_rad.get(leaf_id, 0.0)
        closing = np.array([-math.sin(az), math.cos(az), 0.0])

        def accept(x: int, y: int) -> bool:
            return self.check_world(self.to_world(truth.points_m[y, x]), closing).success
        return accept


def physics_truth_from_scene(scene: GeneratedScene, end_effector: EndEffector | None = None) -> PhysicsTruth:
    """The physics judge's truth of a generated scene: its world sampled for the grasp physics."""
    from services.sim.render import camera_for_world

    cam = camera_for_world(scene.world)
    surfaces = surfaces_of_world(scene.world)
    return PhysicsTruth([WorldPart(surfaces, (0.0, 0.0, 0.0), "")], cam.rotation.astype(np.float64),
                        cam.centre_m.astype(np.float64), end_effector or EndEffector(),
                        {leaf.instance_id: leaf.azimuth_rad for leaf in scene.world.leaves})
