"""The simulated greenhouse: a bed of generated plants and what the gantry's camera sees of it.

Frames: the gantry frame G (X along the bed, Y across, Z up, metres; CONTRACTS.md) and each
plant's own frame (`services.sim.plant`: Z up, origin at its pot's soil-surface centre), whose
axes are parallel to G, so a plant's frame is G shifted by the plant's bed position.

The camera's pose comes from the gantry's machine position through the motion calibration
(`shared.machine.kinematics`, the one implementation motion plans with too; hand-computed poses in
``tests/unit/test_machine_frames.py`` keep a convention error there from cancelling out between
the two). Only the plant nearest
the camera's optical axis is rendered: plants stand 0.75 m apart and the camera sees about
±0.28 m at its imaging height, so a neighbour never enters the view there (leaves that reach in
from outside are part of each `PlantWorld` already). Views from far off any plant show that
plant's pot from afar on a bare ground plane; nothing else is modelled.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from services.sim.plant import ALL_DIFFICULTIES, DIFFICULTIES, PlantWorld, generate_world
from services.sim.render import CameraExtrinsics, RenderedPair, WorldRenderCache, render_pair
from services.sim.scenes import DEFAULT_CALIBRATION
from shared.calibration import StereoCalibration
from shared.errors import BadInput, NotFound
from shared.machine.bed import Bed, BedPlant, grid_bed
from shared.machine.kinematics import (
    MotionCalibration,
    camera_pose_in_gantry,
    default_motion_calibration,
    tool_pose_in_gantry,
)
from shared.machine.limits import MachinePose
from shared.protocols.grbl import format_number
from shared.scene import CameraPose, rpy_deg_from_rotation

__all__ = [
    "GreenhouseConfig",
    "SimPlant",
    "CameraView",
    "Greenhouse",
    "machine_pose_from_axes",
    "camera_pose_from_matrix",
    "rpy_deg_from_rotation",
]


@dataclass(frozen=True)
class GreenhouseConfig:
    bed: Bed = field(default_factory=grid_bed)
    bed_seed: int = 0
    # "easy" | "medium" | "hard" for every plant, or "mixed" (easy, medium, hard in turn).
    difficulty: str = "easy"
    calibration: StereoCalibration = DEFAULT_CALIBRATION
    motion_calibration: MotionCalibration = field(default_factory=default_motion_calibration)
    # Plants whose render caches are kept (each 0.2–0.4 GB at 1440×1080): a job visits plants in
    # turn, so the current one, the next (warmed ahead) and one more.
    render_caches_kept: int = 3


@dataclass(frozen=True)
class SimPlant:
    """A plant of the bed: where it stands (G) and the generated plant (its own frame)."""

    plant_id: str
    x_m: float
    y_m: float
    z_m: float
    seed: int
    world: PlantWorld

    @property
    def origin_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m])

    def to_local(self, pose_g: np.ndarray) -> np.ndarray:
        """A 4×4 pose in G expressed in this plant's frame (a pure translation between them)."""
        local = np.array(pose_g, dtype=float, copy=True)
        local[:3, 3] -= self.origin_m
        return local


@dataclass
class CameraView:
    """One rendered stereo pair and where it was taken from."""

    plant: SimPlant
    pair: RenderedPair
    calibration: StereoCalibration
    camera_pose_g: np.ndarray  # 4×4 left camera pose in G
    camera_pose: CameraPose  # the same, as the message type
    machine: MachinePose


def camera_pose_from_matrix(pose_g: np.ndarray) -> CameraPose:
    return CameraPose.from_rotation(pose_g[:3, :3], pose_g[:3, 3])


def machine_pose_from_axes(axes: Mapping[str, float]) -> MachinePose:
    """The wrist pose from a machine position by axis letter (the emulator's `position()`)."""
    return MachinePose.from_axes({k.upper(): float(v) for k, v in axes.items()})


class Greenhouse:
    """A bed of plants with deterministic seeds derived from `config.bed_seed`.

    Thread-safe for readers; `reset` swaps the whole bed at once.
    """

    def __init__(self, config: GreenhouseConfig | None = None) -> None:
        self.config = config or GreenhouseConfig()
        if self.config.difficulty not in (*ALL_DIFFICULTIES, "mixed"):
            raise BadInput(f"difficulty must be one of {ALL_DIFFICULTIES} or 'mixed', not {self.config.difficulty!r}")
        self._lock = threading.Lock()
        self._bed_seed = self.config.bed_seed
        self._plants = self._make_plants(self._bed_seed)
        self._caches: OrderedDict[str, WorldRenderCache] = OrderedDict()

    # ---- the bed ---------------------------------------------------------------------------

    @property
    def bed_seed(self) -> int:
        return self._bed_seed

    @property
    def calibration(self) -> StereoCalibration:
        return self.config.calibration

    @property
    def motion_calibration(self) -> MotionCalibration:
        return self.config.motion_calibration

    def _make_plants(self, bed_seed: int) -> dict[str, SimPlant]:
        bed = self.config.bed.plants
        seeds = np.random.default_rng(bed_seed).integers(0, 2**31 - 1, size=len(bed))
        plants: dict[str, SimPlant] = {}
        for i, (spot, seed) in enumerate(zip(bed, seeds, strict=True)):
            difficulty = self.config.difficulty
            if difficulty == "mixed":
                difficulty = DIFFICULTIES[i % len(DIFFICULTIES)]
            world = generate_world(int(seed), difficulty)
            plants[spot.plant_id] = SimPlant(spot.plant_id, spot.x_m, spot.y_m, spot.z_m, int(seed), world)
        return plants

    def reset(self, bed_seed: int | None = None) -> int:
        """Regenerate the bed (same seed when None: the same plants again); returns the seed."""
        seed = self._bed_seed if bed_seed is None else int(bed_seed)
        plants = self._make_plants(seed)
        with self._lock:
            self._bed_seed, self._plants = seed, plants
            self._caches.clear()
        return seed

    def plants(self) -> list[SimPlant]:
        with self._lock:
            return list(self._plants.values())

    def plant(self, plant_id: str) -> SimPlant:
        with self._lock:
            try:
                return self._plants[plant_id]
            except KeyError:
                raise NotFound(f"no plant {plant_id!r} on the bed") from None

    def bed(self) -> list[BedPlant]:
        return list(self.config.bed.plants)

    def nearest_plant(self, x_m: float, y_m: float) -> SimPlant:
        """The plant whose pot centre is nearest (x_m, y_m) in G's XY plane."""
        plants = self.plants()
        if not plants:
            raise NotFound("the bed has no plants")
        return min(plants, key=lambda p: (p.x_m - x_m) ** 2 + (p.y_m - y_m) ** 2)

    # ---- poses -----------------------------------------------------------------------------

    def camera_pose_g(self, machine: MachinePose) -> np.ndarray:
        return camera_pose_in_gantry(self.config.motion_calibration, machine)

    def tool_pose_g(self, machine: MachinePose) -> np.ndarray:
        return tool_pose_in_gantry(self.config.motion_calibration, machine)

    def plant_in_view(self, camera_pose_g: np.ndarray) -> SimPlant:
        """The plant nearest where the optical axis meets the bed (the camera's centre when it
        looks straight down)."""
        centre = camera_pose_g[:3, 3]
        axis = camera_pose_g[:3, 2]
        plants = self.plants()
        soil_z = float(np.mean([p.z_m for p in plants])) if plants else 0.0
        if axis[2] < -1e-6:
            t = (soil_z - centre[2]) / axis[2]
            hit = centre + axis * t
        else:
            hit = centre
        return self.nearest_plant(float(hit[0]), float(hit[1]))

    def extrinsics(self, camera_pose_g: np.ndarray, plant: SimPlant) -> CameraExtrinsics:
        local = plant.to_local(camera_pose_g)
        return CameraExtrinsics(local[:3, :3].astype(np.float32), local[:3, 3].astype(np.float32))

    # ---- rendering -------------------------------------------------------------------------

    def render_cache(self, plant: SimPlant) -> WorldRenderCache:
        """The render cache of `plant`'s world (the least recently used plant's is dropped)."""
        with self._lock:
            cache = self._caches.get(plant.plant_id)
            if cache is None or cache.world is not plant.world:
                cache = WorldRenderCache(plant.world)
                self._caches[plant.plant_id] = cache
            self._caches.move_to_end(plant.plant_id)
            while len(self._caches) > max(1, self.config.render_caches_kept):
                self._caches.popitem(last=False)
            return cache

    def render(self, machine: MachinePose | Mapping[str, float]) -> CameraView:
        """The stereo pair the camera sees with the gantry at `machine` (mm / degrees).

        CPU heavy on a plant's first view (about 1 s at 1440×1080 on two cores), much less once its
        world's render cache is warm (`warm`): call it from a worker thread. The pair's arrays are
        read-only (a repeat of the same pose shares them).
        """
        pose = machine if isinstance(machine, MachinePose) else machine_pose_from_axes(machine)
        cam_g = self.camera_pose_g(pose)
        plant = self.plant_in_view(cam_g)
        pair = render_pair(plant.world, self.config.calibration, self.extrinsics(cam_g, plant), cache=self.render_cache(plant))
        return CameraView(plant, pair, self.config.calibration, cam_g, camera_pose_from_matrix(cam_g), pose)

    def next_plant(self, plant: SimPlant) -> SimPlant | None:
        """The plant after `plant` in the bed's order (a job's usual order); None after the last."""
        order = [p.plant_id for p in self.config.bed.plants]
        with self._lock:
            if plant.plant_id not in order:
                return None
            for plant_id in order[order.index(plant.plant_id) + 1:]:
                if plant_id in self._plants:
                    return self._plants[plant_id]
        return None

    def pose_over(self, machine: MachinePose, here: SimPlant, there: SimPlant) -> MachinePose:
        """`machine` moved by the bed offset from `here` to `there`: the same view of the other plant,
        each axis rounded as the controller reports it (so a camera sent there renders the same pose)."""
        delta_mm = (there.origin_m - here.origin_m) * 1000.0

        def axis(value: float) -> float:
            return float(format_number(value))

        return dataclasses.replace(machine, x_mm=axis(machine.x_mm + float(delta_mm[0])),
                                   y_mm=axis(machine.y_mm + float(delta_mm[1])), z_mm=axis(machine.z_mm + float(delta_mm[2])))

    def warm(self, machine: MachinePose) -> SimPlant:
        """Render the pair the camera would see at `machine` into its plant's cache (a read-ahead:
        a later `render` of that pose, or of another at the same height, is then quick)."""
        cam_g = self.camera_pose_g(machine)
        plant = self.plant_in_view(cam_g)
        render_pair(plant.world, self.config.calibration, self.extrinsics(cam_g, plant), cache=self.render_cache(plant))
        return plant
