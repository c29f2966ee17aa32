"""The perception service's core: camera → depth + leaves → LeafScene on Zenoh (HTTP is `app.py`).

- ``…/perception/capture`` (queryable, CaptureRequest): grab a pair, perceive, publish the
  LeafScene on ``…/perception/scene`` and answer the query with the same bytes; the raw pair is
  published afterwards on ``…/perception/frame`` (PNG images), off the capture's critical path;
- uploads (``POST /v1/perceive``) are perceived the same way and published only when asked;
- follows ``…/grasp/plan`` so that the latest scene's picture can show the grasp chosen on it.

Perception runs on one worker thread, the camera on another; the event loop only schedules.
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import cv2
import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from pydantic import BaseModel, Field

from services.perception.cameras import StereoCamera, StereoFrame, make_camera
from services.perception.outputs import scene_overlay
from services.perception.pipeline import Perception
from services.perception.settings import PerceptionSettings
from shared.budget import LearnedBudget
from shared.calibration import Rectifier, StereoCalibration, parse_calibration
from shared.errors import BadInput, DeviceNotConnected, DeviceTimeout, LeafGraspError, NotFound
from shared.images import decode_image
from shared.messages import CaptureRequest, StereoFrameInfo
from shared.plan import GraspPlan
from shared.plan_picture import draw_plan
from shared.scene import CameraPose, LeafScene, SceneInfo
from shared.scene_wire import encode_scene, encode_scene_header
from shared.tasks import BackgroundTasks
from shared.wire import EncodedImage, decode, encode, jpeg_frame
from shared.zenoh_io.keys import Topic
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import QueryRequest

__all__ = ["CameraStatus", "PayloadTooLarge", "PerceptionService", "image_size"]

log = logging.getLogger(__name__)

SERVICE_NAME = "perception"
MIN_IMAGE_SIDE_PX = 64


class PayloadTooLarge(BadInput):
    code = "payload_too_large"
    http_status = 413


class CameraStatus(BaseModel):
    """``GET /v1/camera``."""

    driver: str
    connected: bool
    calibration: StereoCalibration | None = None
    last_frame_age_s: float | None = None
    frames: int = 0
    last_error: str | None = None
    frame_budget_s: float | None = Field(None, description="how long a capture waits for a frame now (learned)")
    frame_budget: str | None = Field(None, description="how that budget was set")


# --------------------------------------------------------------------------------------------
# Pure helpers

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_size(data: bytes) -> tuple[Literal["png", "jpeg"], int, int] | None:
    """(format, width, height) from a PNG's or JPEG's header without decoding; None otherwise.

    Read before decoding so that a small file announcing a gigapixel image is refused unopened.
    """
    if data.startswith(_PNG_SIGNATURE) and len(data) >= 24 and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return "png", width, height
    if data.startswith(b"\xff\xd8"):
        frame = jpeg_frame(memoryview(data))  # the wire codec's SOFn reader: one JPEG header parser
        return None if frame is None else ("jpeg", frame[1], frame[0])
    return None


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise LeafGraspError("the picture could not be encoded as PNG")
    return buf.tobytes()


# --------------------------------------------------------------------------------------------


class _Metrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.perceive_duration = Histogram(
            "leafgrasp_perceive_duration_seconds",
            "Wall time of one perception (stereo pair to LeafScene), seconds",
            buckets=(0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0),
            registry=registry,
        )
        self.scenes = Counter(
            "leafgrasp_scenes_total", "LeafScenes produced, by source", ["source"], registry=registry
        )
        self.captures = Counter(
            "leafgrasp_captures_total", "Capture queries, by result", ["result"], registry=registry
        )
        self.frames = Counter(
            "leafgrasp_frames_published_total", "Stereo frames published on …/perception/frame", registry=registry
        )
        for source in ("capture", "upload"):
            self.scenes.labels(source)
        self.frame_budget = Gauge(
            "leafgrasp_perception_frame_budget_seconds",
            "How long a capture waits for a camera frame: headroom x p95 of recent grabs, floored",
            registry=registry,
        )


class PerceptionService:
    """One gantry's perception service; `start`/`stop` run on the loop that serves it.

    `camera` and `perception` may be given (tests); otherwise they are built from the settings.
    """

    def __init__(
        self,
        settings: PerceptionSettings,
        registry: CollectorRegistry,
        *,
        camera: StereoCamera | None = None,
        perception: Perception | None = None,
    ) -> None:
        self.settings = settings
        self.gantry_id = settings.gantry_id
        self.metrics = _Metrics(registry)
        self.camera: StereoCamera = camera if camera is not None else make_camera(settings.camera_config())
        self.perception = perception
        self.node = ZenohNode(
            service=SERVICE_NAME, gantry_id=self.gantry_id, endpoint=settings.zenoh_connect, declare=self._declare, log=log,
            http_url=settings.advertised_http_url(),
            credentials=settings.zenoh_auth(),
        )
        self._tasks = BackgroundTasks(log)
        self._perceive_pool = ThreadPoolExecutor(1, thread_name_prefix="perceive")
        self._camera_pool = ThreadPoolExecutor(1, thread_name_prefix="perception-camera")
        self._capture_lock = asyncio.Lock()
        self._camera_error: str | None = None
        self._latest_scene: LeafScene | None = None
        self._plans_by_scene: OrderedDict[str, GraspPlan] = OrderedDict()
        self._picture: tuple[tuple[str, str | None], bytes] | None = None
        self._stopping = False
        # The frame wait is learned from the camera's own grab times on this machine (a sim frame
        # took 1.2 s idle and 4.5–6.4 s with one busy process beside it; a 5 s constant failed).
        self.frame_budget = LearnedBudget(
            "camera frame",
            floor_s=settings.grab_timeout_s,
            initial_s=settings.grab_timeout_initial_s,
            headroom=settings.budget_headroom,
            ceiling_s=max(settings.grab_timeout_s, settings.grab_timeout_max_s),
        )
        self._frame_budget_logged_s = self.frame_budget.timeout_s
        self.metrics.frame_budget.set(self._frame_budget_logged_s)
        log.info("%s", self.frame_budget.describe())

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.perception is None:
            # Model files (RAFT, YOLO) load here; a bad path fails the start-up loudly.
            self.perception = await loop.run_in_executor(
                self._perceive_pool, Perception, self.settings.perception_config()
            )
        self.node.start()
        self._tasks.spawn(self._keep_camera_connected(), "perception camera watchdog")

    async def stop(self) -> None:
        self._stopping = True
        await self.node.stop()
        await self._tasks.cancel_all()
        await asyncio.get_running_loop().run_in_executor(self._camera_pool, self.camera.close)
        for pool in (self._perceive_pool, self._camera_pool):
            pool.shutdown(wait=True)

    def readiness(self) -> dict[str, bool]:
        return {"zenoh": self.node.ready and not self._stopping, "camera": self.camera.is_connected}

    async def _declare(self, node: ZenohNode) -> None:
        node.subscribe(node.key(Topic.GRASP_PLAN), self._on_plan, maxsize=16, name="perception plans")
        node.serve(node.key(Topic.PERCEPTION_CAPTURE), self._on_capture)

    async def _keep_camera_connected(self) -> None:
        loop = asyncio.get_running_loop()
        delay = 0.25
        while True:
            if not self.camera.is_connected:
                try:
                    await loop.run_in_executor(self._camera_pool, self.camera.connect)
                except LeafGraspError as exc:
                    if exc.message != self._camera_error:
                        log.warning("%s camera not connected: %s", self.camera.driver, exc.message)
                    self._camera_error = exc.message
                    delay = min(delay * 2, 5.0)
                else:
                    log.info("%s camera connected", self.camera.driver)
                    self._camera_error = None
                    delay = 0.25
            await asyncio.sleep(delay if not self.camera.is_connected else 1.0)

    def camera_status(self) -> CameraStatus:
        cam = self.camera
        return CameraStatus(
            driver=cam.driver,
            connected=cam.is_connected,
            calibration=cam.calibration,
            last_frame_age_s=cam.last_frame_age_s,
            frames=cam.frames,
            last_error=self._camera_error,
            frame_budget_s=round(self.frame_budget.timeout_s, 3),
            frame_budget=self.frame_budget.describe(),
        )

    # ---------------------------------------------------------------------------------------
    # Perceiving

    def _perceive_sync(
        self,
        left: np.ndarray,
        right: np.ndarray,
        calibration: StereoCalibration | Rectifier,
        *,
        cycle_id: str | None,
        plant_id: str | None,
        camera_pose: CameraPose | None,
        publish: bool,
    ) -> LeafScene:
        assert self.perception is not None
        t0 = time.perf_counter()
        scene = self.perception.perceive(
            left, right, calibration, cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose
        )
        self.metrics.perceive_duration.observe(time.perf_counter() - t0)
        if publish:
            self.node.put(self.node.key(Topic.PERCEPTION_SCENE), encode_scene(scene))
        return scene

    async def capture(self, request: CaptureRequest) -> LeafScene:
        """Grab, perceive, publish the scene; returns it."""
        loop = asyncio.get_running_loop()
        async with self._capture_lock:
            if not self.camera.is_connected:
                why = f": {self._camera_error}" if self._camera_error else ""
                raise DeviceNotConnected(f"{self.camera.driver} camera is not connected{why}")
            frame = await self._grab(loop)
            pose = request.camera_pose or frame.camera_pose
            scene = await loop.run_in_executor(
                self._perceive_pool,
                lambda: self._perceive_sync(
                    frame.left_bgr,
                    frame.right_bgr,
                    frame.calibration,
                    cycle_id=request.cycle_id,
                    plant_id=request.plant_id,
                    camera_pose=pose,
                    publish=True,
                ),
            )
        self._latest_scene = scene
        self.metrics.scenes.labels("capture").inc()
        log.info(
            "cycle %s: scene %s with %d leaves (%.0f ms)",
            request.cycle_id,
            scene.info.scene_id,
            len(scene.leaves),
            scene.info.timing_ms.get("total", 0.0),
        )
        if self.settings.publish_frames:
            self._tasks.spawn(self._publish_frame(frame, request, pose), f"frame {frame.frame_id}")
        return scene

    async def _grab(self, loop: asyncio.AbstractEventLoop) -> StereoFrame:
        """One frame within the learned frame budget; its time (or a timeout's full wait) is learned."""
        budget_s = self.frame_budget.timeout_s
        t0 = time.perf_counter()
        try:
            frame: StereoFrame = await loop.run_in_executor(self._camera_pool, self.camera.grab, budget_s)
        except DeviceTimeout:
            self.frame_budget.observe(time.perf_counter() - t0)
            self._note_budget()
            raise
        self.frame_budget.observe(time.perf_counter() - t0)
        self._note_budget()
        return frame

    def _note_budget(self) -> None:
        before, now = self._frame_budget_logged_s, self.frame_budget.timeout_s
        self.metrics.frame_budget.set(now)
        if abs(now - before) > 0.25 * before:  # a step worth a line, not every frame
            self._frame_budget_logged_s = now
            log.info("%s", self.frame_budget.describe())

    async def _on_capture(self, query: QueryRequest) -> bytes:
        try:
            if query.payload is None:
                raise BadInput("a capture query needs a CaptureRequest payload")
            request, _ = decode(query.payload, CaptureRequest)
            scene = await self.capture(request)
        except LeafGraspError as exc:
            self.metrics.captures.labels(exc.code).inc()
            raise
        self.metrics.captures.labels("ok").inc()
        # The header only: the scene itself went to grasp on `…/perception/scene`.
        return encode_scene_header(scene)

    async def _publish_frame(self, frame: StereoFrame, request: CaptureRequest, pose: CameraPose | None) -> None:
        info = StereoFrameInfo(
            frame_id=frame.frame_id,
            cycle_id=request.cycle_id,
            plant_id=request.plant_id,
            captured_at=frame.captured_at,
            calibration=frame.calibration,
            camera_pose=pose,
        )

        def work() -> None:
            payload = encode(
                info,
                images={"left_bgr": EncodedImage(frame.left_bgr), "right_bgr": EncodedImage(frame.right_bgr)},
            )
            self.node.put(self.node.key(Topic.PERCEPTION_FRAME), payload)

        await asyncio.to_thread(work)
        self.metrics.frames.inc()

    def _check_upload(self, name: str, data: bytes) -> tuple[int, int]:
        if len(data) > self.settings.max_upload_bytes:
            raise PayloadTooLarge(f"{name} image is larger than {self.settings.max_upload_bytes} bytes")
        found = image_size(data)
        if found is None:
            raise BadInput(f"{name} is not a PNG or JPEG image", code="bad_image")
        _, width, height = found
        if width < MIN_IMAGE_SIDE_PX or height < MIN_IMAGE_SIDE_PX:
            raise BadInput(
                f"{name} is {width}x{height}; images need at least {MIN_IMAGE_SIDE_PX} px on each side",
                code="bad_image",
            )
        if width * height > self.settings.max_upload_pixels:
            raise PayloadTooLarge(f"{name} is {width}x{height}, more than {self.settings.max_upload_pixels} pixels")
        return width, height

    def _parse_upload_calibration(self, text: str, width: int, height: int) -> StereoCalibration | Rectifier:
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise BadInput(f"calibration is not valid JSON: {exc}", code="bad_calibration") from exc
        if not isinstance(data, dict):
            raise BadInput("calibration must be a JSON object", code="bad_calibration")
        # The size is checked before anything is built from it: an unrectified calibration
        # allocates remap tables of the size it names.
        for field, want in (("width", width), ("height", height)):
            value = data.get(field)
            if value is None:
                raise BadInput(f"calibration field '{field}': Field required", code="bad_calibration")
            if not isinstance(value, int | float) or isinstance(value, bool) or value != want:
                raise BadInput(
                    f"calibration field '{field}' is {value!r} but the images are {width}x{height}",
                    code="size_mismatch",
                )
        try:
            calibration = parse_calibration(data)
        except (cv2.error, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise BadInput(f"calibration cannot be used: {exc}", code="bad_calibration") from exc
        calib = calibration.calibration if isinstance(calibration, Rectifier) else calibration
        assert self.perception is not None
        near = self.perception.config.depth.min_depth_m
        disparity = calib.disparity_from_depth(near)
        if not np.isfinite(disparity) or disparity > calib.width or disparity < -calib.width:
            raise BadInput(
                f"calibration gives a disparity of {disparity:.0f} px at the nearest working depth "
                f"{near} m, beyond the image width {calib.width} px: fx, baseline_m or doffs_px is wrong",
                code="bad_calibration",
            )
        return calibration

    async def perceive_upload(
        self,
        left_data: bytes,
        right_data: bytes,
        calibration_json: str,
        *,
        publish: bool = False,
        cycle_id: str | None = None,
        plant_id: str | None = None,
    ) -> LeafScene:
        """Perceive an uploaded pair; BadInput (4xx) for anything unusable in it."""
        lw, lh = self._check_upload("left", left_data)
        rw, rh = self._check_upload("right", right_data)
        if (lw, lh) != (rw, rh):
            raise BadInput(f"left image is {lw}x{lh} but right is {rw}x{rh}", code="size_mismatch")
        calibration = self._parse_upload_calibration(calibration_json, lw, lh)
        loop = asyncio.get_running_loop()

        def work() -> LeafScene:
            left = decode_image(left_data, "left")
            right = decode_image(right_data, "right")
            if left.shape != right.shape or left.shape[:2] != (lh, lw):
                raise BadInput("decoded images do not have the size their headers announce", code="bad_image")
            try:
                return self._perceive_sync(
                    left, right, calibration, cycle_id=cycle_id, plant_id=plant_id, camera_pose=None, publish=publish
                )
            except cv2.error as exc:
                # OpenCV refuses some degenerate inputs (a calibration that passed our checks
                # but not its own): the input is at fault, not the service.
                log.warning("upload could not be perceived: %s", exc)
                raise BadInput(f"the image pair could not be processed: {exc.err}", code="unprocessable") from exc

        scene = await loop.run_in_executor(self._perceive_pool, work)
        self.metrics.scenes.labels("upload").inc()
        if publish:
            self._latest_scene = scene
        return scene

    # ---------------------------------------------------------------------------------------
    # Latest scene and its picture

    def latest_scene_info(self) -> SceneInfo:
        if self._latest_scene is None:
            raise NotFound("no scene has been captured yet")
        return self._latest_scene.info

    async def _on_plan(self, payload: bytes) -> None:
        plan, _ = decode(payload, GraspPlan)  # BadInput: logged by the node as a refused message
        self._plans_by_scene[plan.scene] = plan
        self._plans_by_scene.move_to_end(plan.scene)
        while len(self._plans_by_scene) > 32:
            self._plans_by_scene.popitem(last=False)

    def plan_for(self, scene_id: str) -> GraspPlan | None:
        return self._plans_by_scene.get(scene_id)

    async def latest_scene_png(self) -> bytes:
        """The latest scene's overlay (leaves, stems, depth) with its plan's grasp when one came."""
        scene = self._latest_scene
        if scene is None:
            raise NotFound("no scene has been captured yet")
        plan = self._plans_by_scene.get(scene.info.scene_id)
        key = (scene.info.scene_id, plan.plan_id if plan is not None else None)
        cached = self._picture
        if cached is not None and cached[0] == key:
            return cached[1]

        def work() -> bytes:
            picture = scene_overlay(scene)
            if plan is not None:
                picture = draw_plan(picture, plan)
            return _png(picture)

        png = await asyncio.to_thread(work)
        self._picture = (key, png)
        return png
