"""An in-process `PlanSource`: the simulated camera, perception and the grasp planner in one process.

A composition module (it may import sim, perception and grasp; motion never imports it: the
source is handed to `MotionService(plan_source=…)` / `create_app(plan_source=…)` as an object).
The camera is either the sim twin in this process (`TwinCamera`, renders at the emulated
gantry's current pose) or a sim service over HTTP (`HttpSimCamera`, ``GET /v1/camera/stereo``).
Motion's own default is the perception and grasp services over Zenoh.
"""

from __future__ import annotations

import asyncio
import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import numpy as np

from services.grasp.commands import load_planner
from services.grasp.planner import GraspPlanner
from services.motion.plan_source import PlanSource
from services.perception.pipeline import Perception
from shared.calibration import StereoCalibration
from shared.errors import DependencyUnavailable, LeafGraspError
from shared.messages import StereoFrameInfo
from shared.plan import GraspPlan
from shared.scene import CameraPose
from shared.wire import decode

if TYPE_CHECKING:
    from services.sim.app import SimTwin

__all__ = ["StereoFrame", "SimCamera", "TwinCamera", "HttpSimCamera", "LocalPlanSource"]

log = logging.getLogger(__name__)


@dataclass
class StereoFrame:
    left_bgr: np.ndarray
    right_bgr: np.ndarray
    calibration: StereoCalibration
    plant_id: str | None
    camera_pose: CameraPose | None  # where the sim says the camera was


class SimCamera(ABC):
    @abstractmethod
    async def capture(self) -> StereoFrame: ...

    async def aclose(self) -> None:
        return None


class TwinCamera(SimCamera):
    """Renders the in-process twin's view at its gantry's current pose (in a worker thread)."""

    def __init__(self, twin: SimTwin) -> None:
        self.twin = twin

    async def capture(self) -> StereoFrame:
        view = await asyncio.to_thread(self.twin.render_current)
        return StereoFrame(view.pair.left_bgr, view.pair.right_bgr, view.calibration, view.plant.plant_id, view.camera_pose)


class HttpSimCamera(SimCamera):
    """``GET <sim>/v1/camera/stereo`` (the wire format of `shared.wire`)."""

    def __init__(self, base_url: str, *, timeout_s: float = 30.0) -> None:
        self.base_url = base_url.rstrip("/")
        self._client = httpx.AsyncClient(base_url=self.base_url, timeout=timeout_s)

    async def capture(self) -> StereoFrame:
        try:
            response = await self._client.get("/v1/camera/stereo")
        except httpx.HTTPError as exc:
            raise DependencyUnavailable(f"sim camera at {self.base_url} unreachable: {exc}") from exc
        if response.status_code != 200:
            raise DependencyUnavailable(f"sim camera answered {response.status_code}: {response.text[:200]}")
        info, arrays = await asyncio.to_thread(decode, response.content, StereoFrameInfo)
        return StereoFrame(arrays["left_bgr"], arrays["right_bgr"], info.calibration, info.plant_id, info.camera_pose)

    async def aclose(self) -> None:
        await self._client.aclose()


class LocalPlanSource(PlanSource):
    """Capture → `Perception().perceive` → `GraspPlanner.plan`, one plan at a time, off the loop."""

    name = "local"

    def __init__(
        self,
        camera: SimCamera,
        *,
        mode: str = "hybrid",
        model_dir: Path | None = None,
        threads: int = 1,
        perception: Perception | None = None,
        planner: GraspPlanner | None = None,
    ) -> None:
        self.camera = camera
        self.perception = perception if perception is not None else Perception()
        self.planner = planner if planner is not None else load_planner(mode, [], model_dir, threads)
        self._lock = asyncio.Lock()
        self.last_timing_s: dict[str, float] = {}

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        async with self._lock:
            t0 = time.perf_counter()
            frame = await self.camera.capture()
            t1 = time.perf_counter()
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
            self.last_timing_s = {"capture": t1 - t0, "perceive_and_plan": t2 - t1}
            plan.timing_ms["capture"] = (t1 - t0) * 1000
            log.info("cycle %s plant %s: plan %s (%s) in %.2f s", cycle_id, plant_id, plan.status,
                     plan.reason or plan.decided_by, t2 - t0)
            return plan

    def _perceive_and_plan(self, frame: StereoFrame, cycle_id: str, plant_id: str, pose: CameraPose) -> GraspPlan:
        scene = self.perception.perceive(
            frame.left_bgr, frame.right_bgr, frame.calibration,
            scene_id=cycle_id, cycle_id=cycle_id, plant_id=plant_id, camera_pose=pose,
        )
        plan = self.planner.plan(scene).plan
        plan.cycle_id, plan.plant_id = cycle_id, plant_id
        return plan

    async def aclose(self) -> None:
        await self.camera.aclose()

