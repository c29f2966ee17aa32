"""The greenhouse's grasp outcomes: the XM430 emulator's close decided by the one grasp physics.

The gripper's XM430 emulator asks `GraspWorld.obstacle` where its fingers meet something. When a
close starts (torque on, goal on the closed side), the world takes the tool's pose (fingertip
centre and closing axis from the gantry's machine position, through the motion calibration) and
asks `services.sim.grasp_physics.check_grasp` what the fingers met on their way down the true
vertical and what they close on, over every plant of the bed within the fingers' reach (a
neighbour's leaves too, seen by the camera or not). The physical consequence for the servo:

- ``held``: the pads stall at one leaf thickness plus the pads;
- ``double``: they stall at two leaf thicknesses: the gripper reads HELD and the needle fires
  through two leaves (the world records it as ``double``);
- ``stem``: they stall at the stem's diameter plus the pads, far wider than a leaf; the motion
  service tells it from a leaf by that gap (`max_held_shortfall_ticks`) and reports the cycle
  ``empty`` without firing the needle;
- ``blocked``: the fingers close on air (a rigid obstacle stopped the descent above the lamina, or a
  leaf in the way pushed the target out of the slot): the gripper reads EMPTY;
- ``miss``, ``edge``, ``tilt``, ``curl``, ``depth``: nothing stays between the pads; EMPTY.

The decision is latched for the whole close and cleared when the fingers open, so a pose change
with the fingers shut never creates a phantom obstacle. Every close is recorded as a
`GraspAttempt`: `outcome` is what the gripper physically got (held, empty, stem, blocked,
double), `rule` the physics' machine code.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from services.sim.grasp_physics import (
    EndEffector,
    GraspCheck,
    PhysicalOutcome,
    Rule,
    Surfaces,
    WorldPart,
    check_grasp,
    physical_outcome,
    surfaces_of_world,
)
from services.sim.greenhouse import Greenhouse, SimPlant, machine_pose_from_axes
from services.sim.xm430_emulator import XM430Emulator
from shared.machine.limits import MachinePose

__all__ = [
    "OutcomeConfig",
    "GraspAttempt",
    "cached_surfaces",
    "GroundTruthTarget",
    "tool_pose_local",
    "find_target",
    "GraspWorld",
    "WorldXM430",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OutcomeConfig:
    end_effector: EndEffector = field(default_factory=EndEffector)
    sample_spacing_m: float = 0.001


class GraspAttempt(BaseModel):
    """One close of the fingers, as the world judged it (the world's truth, on GET /v1/world)."""

    attempt_id: int
    at: datetime
    plant_id: str | None
    outcome: PhysicalOutcome  # what the gripper got: held | empty | stem | blocked | double
    rule: Rule | None = None  # the physics' machine code (grasp_physics.RULES)
    reason: str
    leaf_id: int | None = None
    coverage: float = 0.0
    edge_margin_mm: float | None = None
    leaves_in_slot: list[int] = []
    blocked_by: str | None = None
    obstacle_ticks: float | None = None
    machine_position: dict[str, float]
    tool_point_gantry_m: tuple[float, float, float]
    tool_point_plant_m: tuple[float, float, float] | None = None
    tool_yaw_deg: float


_CACHE_LOCK = threading.Lock()
_CACHE: dict[tuple[int, str, float], Surfaces] = {}
_KEY_LOCKS: dict[tuple[int, str, float], threading.Lock] = {}
_CACHE_MAX = 64


def cached_surfaces(plant: SimPlant, spacing_m: float = 0.001) -> Surfaces:
    """`surfaces_of_world` of a plant, computed once per process (a plant is its seed and
    difficulty: `generate_world` is deterministic); concurrent callers for the same plant wait
    for one computation, others do not wait at all."""
    key = (plant.seed, plant.world.difficulty, spacing_m)
    with _CACHE_LOCK:
        found = _CACHE.get(key)
        if found is not None:
            return found
        key_lock = _KEY_LOCKS.setdefault(key, threading.Lock())
    with key_lock:
        with _CACHE_LOCK:
            found = _CACHE.get(key)
        if found is None:
            found = surfaces_of_world(plant.world, spacing_m)
            found.grid("leaf")
            found.grid("tube")
            with _CACHE_LOCK:
                if len(_CACHE) >= _CACHE_MAX:
                    old = next(iter(_CACHE))
                    _CACHE.pop(old)
                    _KEY_LOCKS.pop(old, None)
                _CACHE[key] = found
        return found


@dataclass(frozen=True)
class GroundTruthTarget:
    """A tool placement chosen from the plant's true geometry, and what the physics decides there."""

    plant_id: str
    surface_point_local_m: tuple[float, float, float]  # the point a planner would return (plant frame)
    closing_dir_local: tuple[float, float, float]  # horizontal unit vector the fingers close along
    depth_m: float  # the fingertips sit this far below the surface point
    decision: GraspCheck

    def tool_pose_local(self) -> np.ndarray:
        return tool_pose_local(np.asarray(self.surface_point_local_m), np.asarray(self.closing_dir_local), self.depth_m)


def tool_pose_local(point_m: np.ndarray, closing_dir: np.ndarray, depth_m: float) -> np.ndarray:
    """A vertical tool (approach straight down) closing along the horizontal `closing_dir`, with
    the fingertips `depth_m` below `point_m`."""
    x = np.array([closing_dir[0], closing_dir[1], 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, y, z
    pose[:3, 3] = np.asarray(point_m, dtype=float) - np.array([0.0, 0.0, depth_m])
    return pose


def find_target(
    plant: SimPlant,
    surfaces: Surfaces,
    want: Literal["held", "edge", "air", "stem"],
    *,
    depth_m: float = 0.006,
    config: OutcomeConfig | None = None,
) -> GroundTruthTarget:
    """A ground-truth placement for tests and benchmarks, checked with the grasp physics on the
    plant alone:

    - ``held``: a leaf-interior point, fingers closing across the midrib → held;
    - ``edge``: a point on a leaf's true margin, fingers closing across the margin → edge;
    - ``air``: beside the pot, with no tissue or stem anywhere near the slot → miss;
    - ``stem``: on top of a stem, petiole or rachis → stem.
    """
    cfg = config or OutcomeConfig()
    ee = cfg.end_effector
    parts = [WorldPart(surfaces, (0.0, 0.0, 0.0), plant.plant_id)]
    specs = {leaf.instance_id: leaf for leaf in plant.world.leaves}

    def check(point: np.ndarray, closing: np.ndarray, expect: Rule) -> GroundTruthTarget | None:
        tip = np.asarray(point, float) - np.array([0.0, 0.0, depth_m])
        decision = check_grasp(parts, tip, closing, ee, lamina_height_m=depth_m)
        if decision.rule != expect:
            return None
        as_tuple = (float(point[0]), float(point[1]), float(point[2]))
        close = (float(closing[0]), float(closing[1]), 0.0)
        return GroundTruthTarget(plant.plant_id, as_tuple, close, depth_m, decision)

    if want == "air":
        for radius in (0.16, 0.2, 0.12, 0.24):
            for angle in np.linspace(0.0, 2 * np.pi, 24, endpoint=False):
                point = np.array([radius * np.cos(angle), radius * np.sin(angle), 0.03])
                near_leaf = np.linalg.norm(surfaces.leaf_xyz - point, axis=1).min(initial=1.0) < 0.04
                near_tube = np.linalg.norm(surfaces.tube_xyz - point, axis=1).min(initial=1.0) < 0.04
                if near_leaf or near_tube:
                    continue
                found = check(point, np.array([1.0, 0.0, 0.0]), "miss")
                if found is not None:
                    return found
        raise LookupError(f"no clear air beside plant {plant.plant_id}")
    if want == "stem":
        # The top of a tube: its highest surface samples first, fingers closing along X or Y.
        order = np.argsort(-surfaces.tube_xyz[:, 2], kind="stable")
        for i in order[:: max(1, len(order) // 2000)][:2000]:
            for closing in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
                found = check(surfaces.tube_xyz[i].astype(float), closing, "stem")
                if found is not None:
                    return found
        raise LookupError(f"no stem target found on plant {plant.plant_id}")
    order = np.argsort(-surfaces.leaf_edge_mm if want == "held" else surfaces.leaf_edge_mm, kind="stable")
    tried = 0
    for i in order[:: max(1, len(order) // 4000)]:
        edge = float(surfaces.leaf_edge_mm[i])
        if want == "edge" and edge > 1.5 * surfaces.spacing_m * 1000.0:
            break
        if want == "held" and edge < 10.0:
            break
        spec = specs[int(surfaces.leaf_id[i])]
        midrib = np.array([np.cos(spec.azimuth_rad), np.sin(spec.azimuth_rad), 0.0])
        across = np.array([-midrib[1], midrib[0], 0.0])
        point = surfaces.leaf_xyz[i].astype(float)
        if want == "edge":
            # Close along the outward direction at the margin: half the slot is off the leaf.
            same = surfaces.leaf_id == surfaces.leaf_id[i]
            centre = surfaces.leaf_xyz[same].mean(axis=0)
            outward = point - centre
            outward[2] = 0.0
            if np.linalg.norm(outward) < 1e-6:
                continue
            across = outward / np.linalg.norm(outward)
        found = check(point, across, "held" if want == "held" else "edge")
        tried += 1
        if found is not None:
            return found
        if tried > 400:
            break
    raise LookupError(f"no {want} target found on plant {plant.plant_id}")


class GraspWorld:
    """The world behind the gripper emulator's obstacle callback, plus the log of grasp attempts.

    `machine_position` returns the gantry's machine position by axis letter (mm / degrees) — the
    grbl emulator's `position()`; it is called from the servo emulator's thread, once per close.
    """

    def __init__(
        self,
        greenhouse: Greenhouse,
        machine_position: Callable[[], Mapping[str, float]],
        config: OutcomeConfig | None = None,
        *,
        keep_attempts: int = 10_000,
        on_attempt: Callable[[GraspAttempt], None] | None = None,
    ) -> None:
        self.greenhouse = greenhouse
        self.config = config or OutcomeConfig()
        self._machine_position = machine_position
        self._lock = threading.Lock()
        self._attempts: deque[GraspAttempt] = deque(maxlen=keep_attempts)
        self._ids = itertools.count(1)
        self._latched: float | None = None
        self._closing = False
        self._finger_state: Callable[[], tuple[float, float, bool]] | None = None
        self._on_attempt = on_attempt

    # ---- wiring to the servo emulator ------------------------------------------------------

    def bind_servo(self, finger_state: Callable[[], tuple[float, float, bool]]) -> None:
        """`finger_state()` → (present ticks, goal ticks, torque on), read on the servo's thread."""
        self._finger_state = finger_state

    def obstacle(self) -> float | None:
        """The servo emulator's obstacle callback (runs on its thread, every control step)."""
        if self._finger_state is None:
            return None
        pos, goal, torque = self._finger_state()
        sign = self.config.end_effector.closing_sign
        # Stalled on a leaf still counts as closing: the goal stays beyond the present position.
        closing = torque and (goal - pos) * sign > 0.5
        if not closing:
            self._closing = False
            self._latched = None
            return None
        if not self._closing:
            self._closing = True
            try:
                self._latched = self._judge_close()
            except Exception:
                # A world that cannot judge must not wedge the servo; the fingers close freely.
                log.exception("grasp outcome physics failed; treating the close as empty")
                self._latched = None
        return self._latched

    # ---- judging ---------------------------------------------------------------------------

    def surfaces_for(self, plant: SimPlant) -> Surfaces:
        return cached_surfaces(plant, self.config.sample_spacing_m)

    def warm(self, stop: threading.Event | None = None) -> None:
        """Sample every plant of the bed now (a second or so) instead of at its first close,
        where it would delay the servo's replies; `stop` ends it between plants."""
        for plant in self.greenhouse.plants():
            if stop is not None and stop.is_set():
                return
            self.surfaces_for(plant)

    def parts_near(self, x_m: float, y_m: float) -> list[WorldPart]:
        """Every plant of the bed whose surfaces come within the fingers' reach of (x, y) in G,
        placed in G; the nearest plant always (its pot and the floor under it)."""
        reach = self.config.end_effector.reach_m + self.config.end_effector.stem_clearance_mm / 1000.0
        nearest = self.greenhouse.nearest_plant(x_m, y_m)
        parts = []
        for plant in self.greenhouse.plants():
            surfaces = self.surfaces_for(plant)
            x0, x1, y0, y1 = surfaces.bounds_xy()
            lx, ly = x_m - plant.x_m, y_m - plant.y_m
            inside = x0 - reach <= lx <= x1 + reach and y0 - reach <= ly <= y1 + reach
            if inside or plant.plant_id == nearest.plant_id:
                parts.append(WorldPart(surfaces, (plant.x_m, plant.y_m, plant.z_m), plant.plant_id))
        return parts

    def judge(self, machine: MachinePose) -> tuple[GraspCheck, SimPlant, np.ndarray]:
        """The physics' decision with the gantry at `machine` (no side effects): the plant of the
        target leaf (the nearest plant when there is none) and the tool pose in G."""
        tool_g = self.greenhouse.tool_pose_g(machine)
        tip = tool_g[:3, 3]
        parts = self.parts_near(float(tip[0]), float(tip[1]))
        decision = check_grasp(parts, tip, tool_g[:3, 0], self.config.end_effector)
        if decision.target_part is not None:
            plant = self.greenhouse.plant(decision.target_part)
        else:
            plant = self.greenhouse.nearest_plant(float(tip[0]), float(tip[1]))
        return decision, plant, tool_g

    def _judge_close(self) -> float | None:
        axes = dict(self._machine_position())
        machine = machine_pose_from_axes(axes)
        decision, plant, tool_g = self.judge(machine)
        ee = self.config.end_effector
        ticks = None if decision.gap_m is None else ee.ticks_for_gap(decision.gap_m)
        local = plant.to_local(tool_g)[:3, 3]
        attempt = GraspAttempt(
            attempt_id=next(self._ids),
            at=datetime.now(UTC),
            plant_id=plant.plant_id,
            outcome=physical_outcome(decision.rule),
            rule=decision.rule,
            reason=decision.reason,
            leaf_id=decision.leaf_id,
            coverage=decision.coverage,
            edge_margin_mm=decision.edge_mm,
            leaves_in_slot=list(decision.leaves_in_slot),
            blocked_by=decision.blocked_by,
            obstacle_ticks=ticks,
            machine_position=axes,
            tool_point_gantry_m=(float(tool_g[0, 3]), float(tool_g[1, 3]), float(tool_g[2, 3])),
            tool_point_plant_m=(float(local[0]), float(local[1]), float(local[2])),
            tool_yaw_deg=machine.a_deg,
        )
        with self._lock:
            self._attempts.append(attempt)
        if self._on_attempt is not None:
            self._on_attempt(attempt)
        log.info(
            "grasp attempt %d on %s: %s (%s)", attempt.attempt_id, plant.plant_id, decision.rule, decision.reason
        )
        return ticks

    def attempts(self) -> list[GraspAttempt]:
        with self._lock:
            return list(self._attempts)

    def clear(self) -> None:
        with self._lock:
            self._attempts.clear()

    def summary(self) -> dict[str, Any]:
        attempts = self.attempts()
        counts: dict[str, int] = {}
        for a in attempts:
            counts[a.outcome] = counts.get(a.outcome, 0) + 1
        return {"attempts": len(attempts), "by_outcome": counts}


class WorldXM430(XM430Emulator):
    """The XM430 emulator with its obstacle decided by a `GraspWorld`."""

    def __init__(self, world: GraspWorld, **kwargs: Any) -> None:
        kwargs.setdefault("initial_position_ticks", float(world.config.end_effector.open_ticks))
        super().__init__(obstacle=world.obstacle, **kwargs)
        world.bind_servo(self._finger_state_on_thread)

    def _finger_state_on_thread(self) -> tuple[float, float, bool]:
        # Runs inside the emulator's own step (its thread): read the table directly.
        return (
            self._pos,
            float(self._get_name("goal_position")),
            bool(self._get_name("torque_enable")),
        )
