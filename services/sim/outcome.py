"""Grasp outcome physics: whether the fingers close on leaf tissue, decided from the plant's geometry.

The gripper's XM430 emulator asks `GraspWorld.obstacle` where its fingers meet something. When a
close starts (torque on, goal on the closed side), the world looks at the tool's pose (tool point
and yaw from the gantry's machine position, through the motion calibration) and at the dense
surface samples of the plant in view, inside the finger slot:

    closing axis (tool X) ± opening/2, finger width (tool Y) ± width/2,
    tool Z from −slot_depth (up the fingers) to +tip_tolerance (just below the tips).

- a stem, petiole or rachis in the slot: the fingers stall on it, at its diameter plus the pads
  (a gap far wider than a leaf). Recorded as ``stem``; the gripper reads HELD and the motion
  service tells it from a leaf by that gap (`max_held_shortfall_ticks`) and reports the cycle
  ``empty`` with a "thicker than a leaf" reason, without firing the needle;
- one leaf whose tissue covers at least `min_coverage` of the slot footprint and whose pinch
  zone (|x| ≤ pinch_band) lies at least `min_edge_margin_mm` inside that leaf's true outline:
  ``held``, the fingers stall at leaf thickness plus the pads;
- anything else (no tissue, a leaf only partly across the slot, a pinch at its edge): ``empty``,
  the fingers close fully.

The decision is latched for the whole close and cleared when the fingers open, so a pose change
with the fingers shut never creates a phantom obstacle. Simplifications: leaves are rigid sheets
(fingers pass through them on the way down and nothing is pushed aside); only the plant in view
is considered (see `greenhouse`). Every close is recorded as a `GraspAttempt`.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from services.sim.greenhouse import Greenhouse, SimPlant, machine_pose_from_axes
from services.sim.plant import sample_leaf, sample_tube
from services.sim.xm430_emulator import XM430Emulator
from shared.machine.limits import MachinePose

__all__ = [
    "FingerGeometry",
    "OutcomeConfig",
    "PlantSamples",
    "SlotDecision",
    "GraspAttempt",
    "sample_plant",
    "cached_samples",
    "decide_slot",
    "GroundTruthTarget",
    "tool_pose_local",
    "find_target",
    "GraspWorld",
    "WorldXM430",
]

log = logging.getLogger(__name__)

SlotOutcome = Literal["held", "empty", "stem"]


@dataclass(frozen=True)
class FingerGeometry:
    """The two-finger slot and how the servo's ticks map to the gap between the pads."""

    opening_m: float = 0.020  # gap between the pads with the fingers open
    width_m: float = 0.012  # finger width, along tool Y
    slot_depth_m: float = 0.020  # from the fingertips up the fingers (tool −Z)
    tip_tolerance_m: float = 0.001  # tissue this far below the tips is still caught
    open_ticks: int = 2900
    closed_ticks: int = 1100
    pads_m: float = 0.001  # both silicone pads together, fully compressed
    leaf_thickness_m: float = 0.0004

    def ticks_for_gap(self, gap_m: float) -> float:
        """Servo position at which the pads are `gap_m` apart (linear linkage)."""
        frac = min(1.0, max(0.0, gap_m / self.opening_m))
        return self.closed_ticks + frac * (self.open_ticks - self.closed_ticks)

    @property
    def closing_sign(self) -> int:
        return 1 if self.closed_ticks > self.open_ticks else -1


@dataclass(frozen=True)
class OutcomeConfig:
    fingers: FingerGeometry = field(default_factory=FingerGeometry)
    sample_spacing_m: float = 0.0005
    bin_m: float = 0.001  # footprint cells for the coverage measure
    min_coverage: float = 0.85
    pinch_band_m: float = 0.002
    min_edge_margin_mm: float = 2.0


@dataclass
class PlantSamples:
    """Dense surface samples of one plant in its own frame (leaves and tubes apart)."""

    leaf_xyz: np.ndarray  # (N, 3) float32
    leaf_id: np.ndarray  # (N,) int32
    leaf_edge_mm: np.ndarray  # (N,) float32: distance to that leaf's true outline
    tube_xyz: np.ndarray  # (M, 3)
    tube_radius_m: np.ndarray  # (M,)


@dataclass(frozen=True)
class SlotDecision:
    outcome: SlotOutcome
    reason: str
    leaf_id: int | None = None
    coverage: float = 0.0
    edge_margin_mm: float | None = None
    gap_m: float | None = None  # where the pads stall (None: they close fully)
    leaves_in_slot: tuple[int, ...] = ()


class GraspAttempt(BaseModel):
    """One close of the fingers, as the world judged it."""

    attempt_id: int
    at: datetime
    plant_id: str | None
    outcome: SlotOutcome
    reason: str
    leaf_id: int | None = None
    coverage: float = 0.0
    edge_margin_mm: float | None = None
    leaves_in_slot: list[int] = []
    obstacle_ticks: float | None = None
    machine_position: dict[str, float]
    tool_point_gantry_m: tuple[float, float, float]
    tool_point_plant_m: tuple[float, float, float] | None = None
    tool_yaw_deg: float


def sample_plant(plant: SimPlant, spacing_m: float = 0.0005) -> PlantSamples:
    world = plant.world
    leaves = [sample_leaf(leaf, spacing_m) for leaf in world.leaves]
    tubes = [sample_tube(t, spacing_m, world.seed + i) for i, t in enumerate(world.tubes)]
    radii = [np.full(len(s.xyz), t.radius_m, np.float32) for s, t in zip(tubes, world.tubes, strict=True)]
    empty3 = np.zeros((0, 3), np.float32)
    return PlantSamples(
        leaf_xyz=np.concatenate([s.xyz for s in leaves]) if leaves else empty3,
        leaf_id=np.concatenate([s.instance for s in leaves]) if leaves else np.zeros(0, np.int32),
        leaf_edge_mm=np.concatenate([s.edge_mm for s in leaves]) if leaves else np.zeros(0, np.float32),
        tube_xyz=np.concatenate([s.xyz for s in tubes]) if tubes else empty3,
        tube_radius_m=np.concatenate(radii) if radii else np.zeros(0, np.float32),
    )


_CACHE_LOCK = threading.Lock()
_CACHE: dict[tuple[int, str, float], PlantSamples] = {}
_KEY_LOCKS: dict[tuple[int, str, float], threading.Lock] = {}
_CACHE_MAX = 64


def cached_samples(plant: SimPlant, spacing_m: float = 0.0005) -> PlantSamples:
    """`sample_plant`, computed once per process for a plant (a plant is its seed and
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
            found = sample_plant(plant, spacing_m)
            with _CACHE_LOCK:
                if len(_CACHE) >= _CACHE_MAX:
                    old = next(iter(_CACHE))
                    _CACHE.pop(old)
                    _KEY_LOCKS.pop(old, None)
                _CACHE[key] = found
        return found


def _in_slot(points_local: np.ndarray, tool_local: np.ndarray, f: FingerGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Tool-frame coordinates of the points and a mask of those inside the slot volume."""
    rot, origin = tool_local[:3, :3], tool_local[:3, 3]
    reach = math.hypot(f.opening_m, f.width_m, f.slot_depth_m)
    near = np.nonzero(np.abs(points_local - origin).max(axis=1) <= reach)[0]
    p = (points_local[near] - origin) @ rot  # world → tool: Rᵀ(p − t)
    inside = (
        (np.abs(p[:, 0]) <= f.opening_m / 2)
        & (np.abs(p[:, 1]) <= f.width_m / 2)
        & (p[:, 2] >= -f.slot_depth_m)
        & (p[:, 2] <= f.tip_tolerance_m)
    )
    full = np.zeros(len(points_local), bool)
    full[near[inside]] = True
    tool = np.zeros((len(points_local), 3), np.float64)
    tool[near] = p
    return tool, full


def decide_slot(samples: PlantSamples, tool_local: np.ndarray, config: OutcomeConfig | None = None) -> SlotDecision:
    """What the fingers would close on with the tool at `tool_local` (4×4, the plant's frame)."""
    cfg = config or OutcomeConfig()
    f = cfg.fingers
    _, tube_in = _in_slot(samples.tube_xyz, tool_local, f)
    tool_pts, leaf_in = _in_slot(samples.leaf_xyz, tool_local, f)
    ids = np.unique(samples.leaf_id[leaf_in])
    leaves_in = tuple(int(i) for i in ids)
    if tube_in.any():
        radius = float(samples.tube_radius_m[tube_in].max())
        gap = 2 * radius + f.pads_m
        return SlotDecision(
            "stem", f"stem in slot ({2000 * radius:.1f} mm thick)", gap_m=gap, leaves_in_slot=leaves_in
        )
    if not leaves_in:
        return SlotDecision("empty", "no leaf tissue between the fingers")
    nx = max(1, round(f.opening_m / cfg.bin_m))
    ny = max(1, round(f.width_m / cfg.bin_m))
    best: SlotDecision | None = None
    for leaf_id in leaves_in:
        sel = leaf_in & (samples.leaf_id == leaf_id)
        p = tool_pts[sel]
        bx = np.clip(((p[:, 0] + f.opening_m / 2) / f.opening_m * nx).astype(int), 0, nx - 1)
        by = np.clip(((p[:, 1] + f.width_m / 2) / f.width_m * ny).astype(int), 0, ny - 1)
        cells = np.zeros((nx, ny), bool)
        cells[bx, by] = True
        coverage = float(cells.mean())
        pinch = np.abs(p[:, 0]) <= cfg.pinch_band_m
        margin = float(samples.leaf_edge_mm[sel][pinch].min()) if pinch.any() else 0.0
        if coverage < cfg.min_coverage:
            decision = SlotDecision(
                "empty",
                f"leaf {leaf_id} covers only {coverage:.0%} of the slot (needs {cfg.min_coverage:.0%})",
                leaf_id, coverage, margin, leaves_in_slot=leaves_in,
            )
        elif margin < cfg.min_edge_margin_mm:
            decision = SlotDecision(
                "empty",
                f"pinch {margin:.1f} mm from leaf {leaf_id}'s edge (needs {cfg.min_edge_margin_mm:g} mm): it slips out",
                leaf_id, coverage, margin, leaves_in_slot=leaves_in,
            )
        else:
            decision = SlotDecision(
                "held",
                f"leaf {leaf_id} across the slot ({coverage:.0%} covered, pinch {margin:.1f} mm inside its edge)",
                leaf_id, coverage, margin, gap_m=f.leaf_thickness_m + f.pads_m, leaves_in_slot=leaves_in,
            )
        if best is None or (decision.outcome == "held", decision.coverage) > (best.outcome == "held", best.coverage):
            best = decision
    assert best is not None
    return best


@dataclass(frozen=True)
class GroundTruthTarget:
    """A tool placement chosen from the plant's true geometry, and what the world decides there."""

    plant_id: str
    surface_point_local_m: tuple[float, float, float]  # the point a planner would return (plant frame)
    closing_dir_local: tuple[float, float, float]  # horizontal unit vector the fingers close along
    depth_m: float  # the fingertips sit this far below the surface point
    decision: SlotDecision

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
    samples: PlantSamples,
    want: Literal["held", "edge", "air"],
    *,
    depth_m: float = 0.006,
    config: OutcomeConfig | None = None,
) -> GroundTruthTarget:
    """A ground-truth placement for tests and benchmarks, checked with `decide_slot`:

    - ``held``: a leaf-interior point, fingers closing across the midrib → HELD;
    - ``edge``: a point on a leaf's true margin, fingers closing across the margin → EMPTY;
    - ``air``: beside the pot, with no tissue or stem anywhere near the slot → EMPTY.
    """
    cfg = config or OutcomeConfig()
    specs = {leaf.instance_id: leaf for leaf in plant.world.leaves}

    def check(point: np.ndarray, closing: np.ndarray, expect: SlotOutcome) -> GroundTruthTarget | None:
        pose = tool_pose_local(point, closing, depth_m)
        decision = decide_slot(samples, pose, cfg)
        if decision.outcome != expect:
            return None
        as_tuple = (float(point[0]), float(point[1]), float(point[2]))
        close = (float(closing[0]), float(closing[1]), 0.0)
        return GroundTruthTarget(plant.plant_id, as_tuple, close, depth_m, decision)

    if want == "air":
        for radius in (0.16, 0.2, 0.12, 0.24):
            for angle in np.linspace(0.0, 2 * np.pi, 24, endpoint=False):
                point = np.array([radius * np.cos(angle), radius * np.sin(angle), 0.03])
                near_leaf = np.linalg.norm(samples.leaf_xyz - point, axis=1).min(initial=1.0) < 0.04
                near_tube = np.linalg.norm(samples.tube_xyz - point, axis=1).min(initial=1.0) < 0.04
                if near_leaf or near_tube:
                    continue
                found = check(point, np.array([1.0, 0.0, 0.0]), "empty")
                if found is not None:
                    return found
        raise LookupError(f"no clear air beside plant {plant.plant_id}")
    order = np.argsort(-samples.leaf_edge_mm if want == "held" else samples.leaf_edge_mm, kind="stable")
    tried = 0
    for i in order[:: max(1, len(order) // 4000)]:
        edge = float(samples.leaf_edge_mm[i])
        if want == "edge" and edge > 0.6:
            break
        if want == "held" and edge < 10.0:
            break
        spec = specs[int(samples.leaf_id[i])]
        midrib = np.array([np.cos(spec.azimuth_rad), np.sin(spec.azimuth_rad), 0.0])
        across = np.array([-midrib[1], midrib[0], 0.0])
        point = samples.leaf_xyz[i].astype(float)
        if want == "edge":
            # Close along the outward direction at the margin: half the slot is off the leaf.
            same = samples.leaf_id == samples.leaf_id[i]
            centre = samples.leaf_xyz[same].mean(axis=0)
            outward = point - centre
            outward[2] = 0.0
            if np.linalg.norm(outward) < 1e-6:
                continue
            across = outward / np.linalg.norm(outward)
        found = check(point, across, "held" if want == "held" else "empty")
        tried += 1
        if found is not None and (want == "held" or found.decision.leaf_id is not None):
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
        sign = self.config.fingers.closing_sign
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

    def samples_for(self, plant: SimPlant) -> PlantSamples:
        return cached_samples(plant, self.config.sample_spacing_m)

    def warm(self, stop: threading.Event | None = None) -> None:
        """Sample every plant of the bed now (a second or so) instead of at its first close,
        where it would delay the servo's replies; `stop` ends it between plants."""
        for plant in self.greenhouse.plants():
            if stop is not None and stop.is_set():
                return
            self.samples_for(plant)

    def judge(self, machine: MachinePose) -> tuple[SlotDecision, SimPlant, np.ndarray]:
        """The slot decision with the gantry at `machine` (no side effects)."""
        tool_g = self.greenhouse.tool_pose_g(machine)
        plant = self.greenhouse.nearest_plant(float(tool_g[0, 3]), float(tool_g[1, 3]))
        decision = decide_slot(self.samples_for(plant), plant.to_local(tool_g), self.config)
        return decision, plant, tool_g

    def _judge_close(self) -> float | None:
        axes = dict(self._machine_position())
        machine = machine_pose_from_axes(axes)
        decision, plant, tool_g = self.judge(machine)
        ticks = None if decision.gap_m is None else self.config.fingers.ticks_for_gap(decision.gap_m)
        local = plant.to_local(tool_g)[:3, 3]
        attempt = GraspAttempt(
            attempt_id=next(self._ids),
            at=datetime.now(UTC),
            plant_id=plant.plant_id,
            outcome=decision.outcome,
            reason=decision.reason,
            leaf_id=decision.leaf_id,
            coverage=decision.coverage,
            edge_margin_mm=decision.edge_margin_mm,
            leaves_in_slot=list(decision.leaves_in_slot),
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
            "grasp attempt %d on %s: %s (%s)", attempt.attempt_id, plant.plant_id, decision.outcome, decision.reason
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
        kwargs.setdefault("initial_position_ticks", float(world.config.fingers.open_ticks))
        super().__init__(obstacle=world.obstacle, **kwargs)
        world.bind_servo(self._finger_state_on_thread)

    def _finger_state_on_thread(self) -> tuple[float, float, bool]:
        # Runs inside the emulator's own step (its thread): read the table directly.
        return (
            self._pos,
            float(self._get_name("goal_position")),
            bool(self._get_name("torque_enable")),
        )
