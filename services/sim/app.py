"""The sim service: one process is the digital twin of one gantry.

`SimTwin` owns the greenhouse bed, the grblHAL emulator and the XM430 emulator (each on its own
pty, exposed as a stable symlink at a configured path so the motion service's config names a
fixed port) and the outcome physics that decides what the fingers close on. `create_app`
serves it over HTTP: the bed, the world's state and grasp log, the devices' paths, and the
stereo pair the camera sees at the gantry's current pose (wire format, `shared.wire`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import threading
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Histogram
from pydantic import BaseModel, Field

from services.sim.config import SimSettings
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from services.sim.greenhouse import CameraView, Greenhouse, GreenhouseConfig, machine_pose_from_axes
from services.sim.outcome import GraspAttempt, GraspWorld, OutcomeConfig, WorldXM430
from services.sim.read_ahead import ReadAhead
from shared.errors import DependencyUnavailable
from shared.http import new_registry, require_token, service_app
from shared.machine.bed import BedPlant
from shared.messages import StereoFrameInfo
from shared.wire import EncodedImage, encode

__all__ = [
    "DevicePaths",
    "BedView",
    "BedPlantView",
    "GantryView",
    "GripperView",
    "WorldState",
    "ResetRequest",
    "ResetResult",
    "UnplugRequest",
    "UnplugResult",
    "SimTwin",
    "encode_view",
    "create_app",
]

log = logging.getLogger(__name__)


class DevicePaths(BaseModel):
    gantry: str = Field(description="stable path of the grblHAL emulator's serial port")
    gripper: str = Field(description="stable path of the XM430 emulator's serial port")
    gantry_pty: str | None = None
    gripper_pty: str | None = None


class BedPlantView(BedPlant):
    seed: int
    difficulty: str
    leaves: int


class BedView(BaseModel):
    bed_seed: int
    plants: list[BedPlantView]


class GantryView(BaseModel):
    state: str
    homed: bool
    position: dict[str, float]


class GripperView(BaseModel):
    position_ticks: float
    goal_ticks: int
    torque_on: bool
    hardware_error: int


class WorldState(BaseModel):
    bed_seed: int
    gantry: GantryView
    gripper: GripperView
    plant_in_view: str | None
    attempts_by_outcome: dict[str, int]
    attempts: list[GraspAttempt]


class ResetRequest(BaseModel):
    bed_seed: int | None = Field(None, description="regenerate the bed from this seed")
    new_seed: bool = Field(False, description="pick a fresh random seed (ignored when bed_seed is given)")


class ResetResult(BaseModel):
    bed_seed: int
    attempts_cleared: int


SerialDevice = Literal["gantry", "gripper"]
MAX_UNPLUG_S = 120.0


class UnplugRequest(BaseModel):
    duration_s: float = Field(gt=0, le=MAX_UNPLUG_S, description="plugged back in after this many seconds")


class UnplugResult(BaseModel):
    device: SerialDevice
    unplugged: bool = Field(description="the cable is out now")
    replug_in_s: float = Field(description="seconds until it is plugged back in")


class _SimMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.renders = Histogram(
            "leafgrasp_sim_render_duration_seconds",
            "Stereo pair rendering",
            buckets=(0.1, 0.25, 0.5, 1, 2, 4, 8),
            registry=registry,
        )
        self.attempts = Counter(
            "leafgrasp_sim_grasp_attempts_total", "Finger closes judged by the world", ["outcome"], registry=registry
        )


def _link(target: str, link: Path) -> None:
    """Point `link` at `target` atomically (a symlink; replaces a stale one)."""
    link.parent.mkdir(parents=True, exist_ok=True)
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _unlink_if_ours(link: Path, target: str) -> None:
    with contextlib.suppress(OSError):
        if os.readlink(link) == target:
            link.unlink()


class SimTwin:
    """The digital twin: `start()`, point the motion service at `devices()`, `stop()`."""

    def __init__(self, settings: SimSettings | None = None, *, registry: CollectorRegistry | None = None) -> None:
        self.settings = settings or SimSettings()
        cfg = self.settings
        self.registry = registry if registry is not None else new_registry()
        self.metrics = _SimMetrics(self.registry)
        self.greenhouse = Greenhouse(
            GreenhouseConfig(
                bed=cfg.bed(),
                bed_seed=cfg.bed_seed,
                difficulty=cfg.difficulty,
                calibration=cfg.stereo_calibration(),
                motion_calibration=cfg.motion_calibration(),
            )
        )
        self.gantry = GrblEmulator(
            GrblEmulatorConfig(homing_duration_s=cfg.homing_duration_s, max_rate_mm_per_min=cfg.gantry_max_rate_mm_per_min)
        )
        self.world = GraspWorld(
            self.greenhouse,
            self.gantry.position,
            OutcomeConfig(),
            on_attempt=lambda a: self.metrics.attempts.labels(outcome=a.outcome).inc(),
        )
        self.servo = WorldXM430(
            self.world, dxl_id=cfg.gripper_id, speed_ticks_per_s=cfg.gripper_speed_ticks_per_s, name="gripper"
        )
        self._links: list[tuple[Path, str]] = []
        self._started = False
        self._warm_stop = threading.Event()
        self._warmers: list[threading.Thread] = []
        self.read_ahead = self._new_read_ahead()
        self.gantry.on_heading(self._gantry_heading)
        self._replug_timers: dict[str, threading.Timer] = {}

    def _new_read_ahead(self) -> ReadAhead | None:
        cfg = self.settings
        return ReadAhead(self.greenhouse, imaging_height_m=cfg.imaging_height_m) if cfg.read_ahead else None

    def _gantry_heading(self, target: dict[str, float], homing: bool) -> None:
        if self.read_ahead is not None:
            self.read_ahead.gantry_heading(target, homing=homing)

    def start(self) -> SimTwin:
        if self._started:
            return self
        self.gantry.start()
        self.servo.start()
        for link, target in (
            (self.settings.resolved_gantry_link(), self.gantry.port),
            (self.settings.resolved_gripper_link(), self.servo.port),
        ):
            _link(target, link)
            self._links.append((link, target))
        self._started = True
        self._warm_in_background()
        if self.read_ahead is not None:
            self.read_ahead.first_in_bed("at start")
        log.info("sim twin: gantry on %s, gripper on %s", *(str(link) for link, _ in self._links))
        return self

    def _warm_in_background(self) -> None:
        """Sample the plants' surfaces for the outcome physics now, off the servo's thread."""
        self._join_warmers()
        self._warm_stop.clear()
        thread = threading.Thread(target=self.world.warm, args=(self._warm_stop,), name="sim-warm-samples", daemon=True)
        thread.start()
        self._warmers.append(thread)

    def _join_warmers(self) -> None:
        self._warm_stop.set()
        for thread in self._warmers:
            thread.join(timeout=10.0)
        self._warmers = []

    def stop(self) -> None:
        for timer in self._replug_timers.values():
            timer.cancel()
        self._replug_timers = {}
        self._join_warmers()
        if self.read_ahead is not None:
            self.read_ahead.close()
            self.read_ahead = self._new_read_ahead()  # idle until used: a restarted twin reads ahead again
        for link, target in self._links:
            _unlink_if_ours(link, target)
        self._links = []
        self.servo.stop()
        self.gantry.stop()
        self._started = False

    def __enter__(self) -> SimTwin:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._started

    def devices(self) -> DevicePaths:
        def pty(path: str) -> str | None:
            with contextlib.suppress(OSError):
                return os.path.realpath(path)
            return None

        return DevicePaths(
            gantry=str(self.settings.resolved_gantry_link()),
            gripper=str(self.settings.resolved_gripper_link()),
            gantry_pty=pty(self.gantry.port),
            gripper_pty=pty(self.servo.port),
        )

    def unplug(self, device: SerialDevice, duration_s: float) -> UnplugResult:
        """Pull `device`'s cable now and plug it back in after `duration_s` (the fault drills of
        the e2e fault matrix; the pty goes, then a fresh one under the same path). Unplugging a
        device that is out already moves its replug time."""
        emulator = self.gantry if device == "gantry" else self.servo
        old = self._replug_timers.pop(device, None)
        if old is not None:
            old.cancel()
        if emulator.plugged:
            emulator.unplug()
        timer = threading.Timer(duration_s, self._replug, args=(device,))
        timer.daemon = True
        self._replug_timers[device] = timer
        timer.start()
        log.warning("sim: %s unplugged for %.1f s", device, duration_s)
        return UnplugResult(device=device, unplugged=True, replug_in_s=duration_s)

    def _replug(self, device: SerialDevice) -> None:
        emulator = self.gantry if device == "gantry" else self.servo
        self._replug_timers.pop(device, None)
        if self._started and not emulator.plugged:
            emulator.replug()
            log.warning("sim: %s plugged back in", device)

    def bed(self) -> BedView:
        return BedView(
            bed_seed=self.greenhouse.bed_seed,
            plants=[
                BedPlantView(
                    plant_id=p.plant_id,
                    x_m=p.x_m,
                    y_m=p.y_m,
                    z_m=p.z_m,
                    seed=p.seed,
                    difficulty=p.world.difficulty,
                    leaves=len(p.world.leaves),
                )
                for p in self.greenhouse.plants()
            ],
        )

    def render_current(self) -> CameraView:
        """The stereo pair at the gantry's current pose (blocking, CPU heavy on a plant's first view)."""
        started = time.perf_counter()
        position = self.gantry.position()
        if self.read_ahead is not None and self.read_ahead.busy:
            self.read_ahead.wait_for(self.greenhouse.plant_in_view(
                self.greenhouse.camera_pose_g(machine_pose_from_axes(position))).plant_id)
        view = self.greenhouse.render(position)
        elapsed_s = time.perf_counter() - started
        self.metrics.renders.observe(elapsed_s)
        log.info("sim camera: %s pair in %.3f s", view.plant.plant_id, elapsed_s)
        if self.read_ahead is not None:
            self.read_ahead.after_view(view)
        return view

    def world_state(self, *, attempts_limit: int = 200) -> WorldState:
        """Emulator states and the grasp log (blocking: asks the emulator threads)."""
        position = self.gantry.position()
        cam = self.greenhouse.camera_pose_g(machine_pose_from_axes(position))
        attempts = self.world.attempts()
        return WorldState(
            bed_seed=self.greenhouse.bed_seed,
            gantry=GantryView(state=self.gantry.state.value, homed=self.gantry.homed, position=position),
            gripper=GripperView(
                position_ticks=round(self.servo.position_ticks, 2),
                goal_ticks=self.servo.read_field("goal_position"),
                torque_on=bool(self.servo.read_field("torque_enable")),
                hardware_error=self.servo.read_field("hardware_error_status"),
            ),
            plant_in_view=self.greenhouse.plant_in_view(cam).plant_id,
            attempts_by_outcome=self.world.summary()["by_outcome"],
            attempts=attempts[-attempts_limit:],
        )

    def reset(self, bed_seed: int | None = None, *, new_seed: bool = False) -> ResetResult:
        if bed_seed is None and new_seed:
            bed_seed = secrets.randbelow(2**31)
        cleared = len(self.world.attempts())
        seed = self.greenhouse.reset(bed_seed)
        self.world.clear()
        self._warm_in_background()
        if self.read_ahead is not None:
            self.read_ahead.first_in_bed("after a bed reset")
        log.info("sim bed reset: seed %d, %d grasp attempt(s) cleared", seed, cleared)
        return ResetResult(bed_seed=seed, attempts_cleared=cleared)


def encode_view(view: CameraView, *, include_truth: bool = False) -> bytes:
    """The wire message of a rendered pair (`StereoFrameInfo` + PNG images)."""
    info = StereoFrameInfo(
        frame_id=uuid.uuid4().hex,
        plant_id=view.plant.plant_id,
        captured_at=datetime.now(UTC),
        calibration=view.calibration,
        camera_pose=view.camera_pose,
    )
    images = {"left_bgr": EncodedImage(view.pair.left_bgr, "png"), "right_bgr": EncodedImage(view.pair.right_bgr, "png")}
    arrays: dict[str, np.ndarray] = {}
    if include_truth:
        images["labels"] = EncodedImage(view.pair.labels, "png")
        arrays["depth_m"] = view.pair.depth_m
    return encode(info, arrays=arrays, images=images)


def _get_twin(request: Request) -> SimTwin:
    sim: SimTwin | None = request.app.state.service.twin
    if sim is None or not sim.running:
        raise DependencyUnavailable("the sim twin is not running")
    return sim


Twin = Annotated[SimTwin, Depends(_get_twin)]


class _TwinLifecycle:
    """The twin as `service_app` runs a service: built (unless given) in the lifespan, not at
    app construction, since it opens its ptys then; started and stopped off the event loop."""

    def __init__(self, build: Callable[[], SimTwin]) -> None:
        self._build = build
        self.twin: SimTwin | None = None

    async def start(self) -> None:
        self.twin = self._build()
        await asyncio.to_thread(self.twin.start)

    async def stop(self) -> None:
        if self.twin is not None:
            await asyncio.to_thread(self.twin.stop)

    def readiness(self) -> dict[str, bool]:
        return {"emulators": self.twin is not None and self.twin.running}


def create_app(settings: SimSettings | None = None, *, twin: SimTwin | None = None) -> FastAPI:
    cfg = settings or (twin.settings if twin is not None else SimSettings())
    registry = twin.registry if twin is not None else new_registry()
    render_lock = asyncio.Semaphore(1)
    app = service_app(
        title="leafgrasp sim",
        summary="The digital twin of one gantry: a bed of plants, its camera and its serial devices.",
        service=_TwinLifecycle(lambda: twin or SimTwin(cfg, registry=registry)),
        threads=cfg.threads,
        registry=registry,
        api_token=cfg.api_token,
    )
    auth = [Depends(require_token(cfg.api_token))]
    router = APIRouter(prefix="/v1")

    @router.get("/bed", response_model=BedView, summary="The plants, their positions and seeds")
    async def get_bed(sim: Twin) -> BedView:
        return sim.bed()

    @router.get("/world", response_model=WorldState, summary="Emulator states, machine position, grasp log")
    async def get_world(sim: Twin, attempts_limit: Annotated[int, Query(ge=0, le=10_000)] = 200) -> WorldState:
        return await asyncio.to_thread(sim.world_state, attempts_limit=attempts_limit)

    @router.post("/reset", response_model=ResetResult, dependencies=auth, summary="Regenerate the bed, clear the log")
    async def post_reset(sim: Twin, body: ResetRequest | None = None) -> ResetResult:
        req = body or ResetRequest()
        return await asyncio.to_thread(sim.reset, req.bed_seed, new_seed=req.new_seed)

    @router.get("/devices", response_model=DevicePaths, summary="The emulators' serial ports")
    async def get_devices(sim: Twin) -> DevicePaths:
        return sim.devices()

    @router.post(
        "/devices/{device}/unplug",
        response_model=UnplugResult,
        dependencies=auth,
        summary="Pull a serial cable for a while (fault drills)",
    )
    async def post_unplug(sim: Twin, device: SerialDevice, body: UnplugRequest) -> UnplugResult:
        return await asyncio.to_thread(sim.unplug, device, body.duration_s)

    @router.get(
        "/camera/stereo",
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}, "description": "leafgrasp.frame/1 wire message"}},
        summary="The stereo pair at the gantry's current pose (shared.wire: StereoFrameInfo + PNG images)",
    )
    async def get_stereo(
        sim: Twin,
        truth: Annotated[bool, Query(description="add ground-truth 'labels' (PNG) and 'depth_m' (raw)")] = False,
    ) -> Response:
        async with render_lock:  # one render at a time: each takes the CPU for a second or two
            view = await asyncio.to_thread(sim.render_current)
            data = await asyncio.to_thread(encode_view, view, include_truth=truth)
        return Response(
            data,
            media_type="application/octet-stream",
            headers={"X-Plant-Id": view.plant.plant_id, "Cache-Control": "no-store"},
        )

    app.include_router(router)
    return app
