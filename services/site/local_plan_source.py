"""An in-process `PlanSource`: a stereo camera, perception and the grasp planner in one process.

A composition module (it may import sim, perception and grasp; motion never imports it: the
source is handed to `MotionService(plan_source=…)` / `create_app(plan_source=…)` as an object).
The camera is any of perception's `StereoCamera`s: the sim service over HTTP (`SimStereoCamera`)
or the sim twin in this process (`TwinStereoCamera`, renders at the emulated gantry's current
pose). Motion's own default is the perception and grasp services over Zenoh.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

from services.grasp.commands import load_planner
from services.grasp.planner import GraspPlanner
from services.motion.plan_source import PlanSource
from services.perception.cameras.camera import StereoCamera, StereoFrame
from services.perception.pipeline import Perception
from shared.budget import LearnedBudget
from shared.calibration import StereoCalibration
from shared.errors import DeviceTimeout, LeafGraspError
from shared.plan import GraspPlan
from shared.scene import CameraPose

if TYPE_CHECKING:
    from services.sim.app import SimTwin

__all__ = ["TwinStereoCamera", "LocalPlanSource"]

log = logging.getLogger(__name__)


class TwinStereoCamera(StereoCamera):
    """The in-process twin's view at its gantry's current pose, rendered on `grab`."""

    driver = "twin"

    def __init__(self, twin: SimTwin) -> None:
        super().__init__()
        self.twin = twin
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def calibration(self) -> StereoCalibration | None:
        return self.twin.greenhouse.calibration

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _grab(self, timeout_s: float) -> StereoFrame:
        view = self.twin.render_current()
        stamp, mono = self._stamp()
        return StereoFrame(
            left_bgr=view.pair.left_bgr,
            right_bgr=view.pair.right_bgr,
            calibration=view.calibration,
            captured_at=stamp,
            monotonic_s=mono,
            camera_pose=view.camera_pose,
            plant_id=view.plant.plant_id,
            source="twin",
        )


class LocalPlanSource(PlanSource):
    """Capture → `Perception().perceive` → `GraspPlanner.plan`, one plan at a time, off the loop.

    The frame wait and the whole call's budget are learned from their own durations here
    (`shared.budget`); `grab_timeout_s` is the frame wait before the first frame was timed."""

    name = "local"

    def __init__(
        self,
        camera: StereoCamera,
        *,
        grab_timeout_s: float = 30.0,
        mode: str = "hybrid",
        model_dir: Path | None = None,
        threads: int = 1,
        perception: Perception | None = None,
        planner: GraspPlanner | None = None,
    ) -> None:
        self.camera = camera
        self.grab_timeout_s = grab_timeout_s
        self.frame_budget = LearnedBudget("camera frame", floor_s=min(5.0, grab_timeout_s), initial_s=grab_timeout_s,
                                          ceiling_s=max(120.0, grab_timeout_s))
        self.perceive_budget = LearnedBudget("perceive and plan", floor_s=5.0, initial_s=30.0, ceiling_s=120.0)
        self.perception = perception if perception is not None else Perception()
        self.planner = planner if planner is not None else load_planner(mode, [], model_dir, threads)
        self._lock = asyncio.Lock()
        self.last_timing_s: dict[str, float] = {}

    def budget_s(self) -> float:
        return self.frame_budget.timeout_s + self.perceive_budget.timeout_s

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        async with self._lock:
            t0 = time.perf_counter()
            timeout_s = self.frame_budget.timeout_s
            try:
                frame = await asyncio.to_thread(self._grab, timeout_s)
            except DeviceTimeout:
                self.frame_budget.observe(time.perf_counter() - t0)
                raise
            t1 = time.perf_counter()
            self.frame_budget.observe(t1 - t0)
            if frame.plant_id is not None and frame.plant_id != plant_id:
                return GraspPlan(
                    scene=f"{cycle_id}", cycle_id=cycle_id, plant_id=plant_id, status="error",
                    error=f"the camera sees plant {frame.plant_id}, not {plant_id} (bed layouts disagree?)",
                )
            try:
                plan = await asyncio.to_thread(self._perceive_and_plan, frame, cycle_id, plant_id, camera_pose)
            except LeafGraspError as exc:
                return GraspPlan(scene=cycle_id, cycle_id=cycle_id, plant_id=plant_id, status="error", error=exc.message)
            t2 = time.perf_counter()
            self.perceive_budget.observe(t2 - t1)
            self.last_timing_s = {"capture": t1 - t0, "perceive_and_plan": t2 - t1}
            plan.timing_ms["capture"] = (t1 - t0) * 1000
            log.info("cycle %s plant %s: plan %s (%s) in %.2f s", cycle_id, plant_id, plan.status,
                     plan.reason or plan.decided_by, t2 - t0)
            return plan

    def _grab(self, timeout_s: float) -> StereoFrame:
        if not self.camera.is_connected:
            self.camera.connect()
        return self.camera.grab(timeout_s)

    def _perceive_and_plan(self, frame: StereoFrame, cycle_id: str, plant_id: str, pose: CameraPose) -> GraspPlan:
        scene = self.perception.perceive(
            frame.left_bgr, frame.right_bgr, frame.calibration,
            scene_id=cycle_id, cycle_id=cycle_id, plant_id=plant_id, camera_pose=pose,
        )
        plan = self.planner.plan(scene).plan
        plan.cycle_id, plan.plant_id = cycle_id, plant_id
        return plan

    async def aclose(self) -> None:
        await asyncio.to_thread(self.camera.close)

