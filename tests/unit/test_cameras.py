"""Stereo camera drivers: files (scene folders), opencv (a fake VideoCapture), sim (a fake HTTP sim)."""

from __future__ import annotations

import http.server
import json
import socket
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import TypeAdapter

from services.perception.cameras import (
    CameraConfig,
    FilesCameraConfig,
    OpenCVCameraConfig,
    SimCameraConfig,
    StereoCamera,
    make_camera,
)
from services.perception.cameras.files import FilesStereoCamera
from services.perception.cameras.opencv import OpenCVStereoCamera
from services.perception.cameras.sim import FRAME_PATH, SimStereoCamera
from shared.calibration import StereoCalibration
from shared.errors import DeviceError, DeviceNotConnected, DeviceTimeout
from shared.images import write_png
from shared.messages import StereoFrameInfo
from shared.scene import CameraPose
from shared.wire import EncodedImage, encode
from tests.support.wait import wait_for

W, H = 80, 64
CALIB = StereoCalibration(width=W, height=H, fx=100.0, fy=100.0, cx=39.5, cy=31.5, baseline_m=0.05)


def pair(value: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(value)
    left = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    left[0, 0] = right[0, 0] = value % 256  # the frame number, readable back
    return left, right


# ------------------------------------------------------------------------------------------
# files


def write_scenes(root: Path, n: int, calib: dict[str, object] | None = None) -> list[Path]:
    folders = []
    for i in range(n):
        folder = root / f"scene_{i:03d}"
        folder.mkdir(parents=True)
        left, right = pair(i)
        write_png(folder / "left.png", left)
        write_png(folder / "right.png", right)
        (folder / "calib.json").write_text(json.dumps(calib or CALIB.model_dump()))
        folders.append(folder)
    (root / "not_a_scene").mkdir()  # ignored: no images
    return folders


def test_files_camera_replays_in_name_order_and_loops(tmp_path: Path) -> None:
    write_scenes(tmp_path, 3)
    cam = FilesStereoCamera(FilesCameraConfig(folder=tmp_path))
    with pytest.raises(DeviceNotConnected):
        cam.grab(1.0)
    with cam:
        assert cam.is_connected and cam.last_frame_age_s is None
        seen = []
        for _ in range(5):
            frame = cam.grab(1.0)
            seen.append(frame.source)
            assert frame.left_bgr.shape == (H, W, 3) and frame.calibration == CALIB
        assert seen == ["scene_000", "scene_001", "scene_002", "scene_000", "scene_001"]
        np.testing.assert_array_equal(frame.left_bgr, pair(1)[0])
        assert cam.calibration == CALIB and cam.frames == 5
        assert cam.last_frame_age_s is not None and cam.last_frame_age_s < 5
    assert not cam.is_connected


def test_files_camera_without_loop_ends(tmp_path: Path) -> None:
    write_scenes(tmp_path, 1)
    with FilesStereoCamera(FilesCameraConfig(folder=tmp_path, loop=False)) as cam:
        cam.grab(1.0)
        with pytest.raises(DeviceError, match="replayed"):
            cam.grab(1.0)


def test_files_camera_refuses_empty_or_missing_folders(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotConnected, match="holds no folder"):
        FilesStereoCamera(FilesCameraConfig(folder=tmp_path)).connect()
    with pytest.raises(DeviceNotConnected, match="not a folder"):
        FilesStereoCamera(FilesCameraConfig(folder=tmp_path / "missing")).connect()


def test_files_camera_rectifies_an_unrectified_rig(tmp_path: Path) -> None:
    k = [[100.0, 0.0, 39.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]]
    raw = {"width": W, "height": H, "K1": k, "D1": [0.0] * 5, "K2": k, "D2": [0.0] * 5,
           "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "T": [-0.05, 0.0, 0.0], "rectified": False}
    write_scenes(tmp_path, 1, raw)
    with FilesStereoCamera(FilesCameraConfig(folder=tmp_path)) as cam:
        frame = cam.grab(1.0)
    assert frame.calibration.rectified and frame.calibration.baseline_m == pytest.approx(0.05)
    assert frame.left_bgr.shape == (H, W, 3)


def test_files_camera_reports_a_bad_scene(tmp_path: Path) -> None:
    (folder,) = write_scenes(tmp_path, 1)
    (folder / "calib.json").write_text(json.dumps({**CALIB.model_dump(), "width": W + 2}))
    with FilesStereoCamera(FilesCameraConfig(folder=tmp_path)) as cam, pytest.raises(DeviceError, match="scene_000"):
        cam.grab(1.0)


# ------------------------------------------------------------------------------------------
# opencv, with fake devices


class FakeCapture:
    """A VideoCapture (the driver's `VideoCaptureLike`) that makes numbered frames at `fps`;
    `paused` stops them, `broken` fails reads.

    Injected rather than subclassing ``cv2.VideoCapture``: OpenCV's Python type has no instance
    dict support, and a subclass instance holding attributes segfaults when it is collected.
    """

    def __init__(self, shape: tuple[int, int, int], fps: float = 200.0, opened: bool = True) -> None:
        self.shape, self.period, self.opened = shape, 1.0 / fps, opened
        self.count = 0
        self.paused = threading.Event()
        self.broken = threading.Event()
        self.released = False
        self.props: dict[int, float] = {}
        self._clock = threading.Event()  # never set: its wait() is the frame clock

    def isOpened(self) -> bool:  # noqa: N802
        return self.opened and not self.released

    def set(self, prop_id: int, value: float) -> bool:
        self.props[prop_id] = value
        return True

    def grab(self) -> bool:
        self._clock.wait(self.period)
        if self.broken.is_set() or self.paused.is_set() or self.released:
            return False
        self.count += 1
        return True

    def retrieve(self) -> tuple[bool, np.ndarray | None]:
        frame = np.full(self.shape, self.count % 256, np.uint8)
        return True, frame

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self.grab():
            return False, None
        return self.retrieve()

    def release(self) -> None:
        self.released = True


@pytest.fixture
def calib_file(tmp_path: Path) -> Path:
    path = tmp_path / "calib.json"
    path.write_text(CALIB.model_dump_json())
    return path


def opencv_camera(calib_file: Path, caps: dict[object, FakeCapture], **config: object) -> OpenCVStereoCamera:
    cfg = OpenCVCameraConfig(calibration_path=calib_file, width=2 * W, height=H, fps=30, **config)  # type: ignore[arg-type]
    return OpenCVStereoCamera(cfg, capture_factory=lambda device: caps[device])


def test_opencv_side_by_side_next_frame_and_latest(calib_file: Path) -> None:
    fake = FakeCapture((H, 2 * W, 3))
    cam = opencv_camera(calib_file, {0: fake})
    with cam:
        assert cam.is_connected
        assert fake.props[cv2.CAP_PROP_FRAME_WIDTH] == 2 * W and fake.props[cv2.CAP_PROP_FPS] == 30
        first = cam.grab(2.0)
        assert first.left_bgr.shape == first.right_bgr.shape == (H, W, 3)
        assert first.calibration == CALIB and first.source == "opencv:0"
        n1 = int(first.left_bgr[0, 0, 0])
        second = cam.grab(2.0)  # "next frame": newer than any frame before the call
        assert int(second.left_bgr[0, 0, 0]) != n1 and second.monotonic_s > first.monotonic_s
        latest = cam.read_latest(max_age_s=1.0)
        assert latest.age_s() < 1.0
        # The device stops delivering: the next frame times out, the latest frame grows old.
        fake.paused.set()
        with pytest.raises(DeviceTimeout, match="no frame within"):
            cam.grab(0.05)
        wait_for(lambda: _too_old(cam, 0.03), timeout_s=5.0, what="latest frame older than 30 ms")
        fake.paused.clear()
        assert cam.grab(2.0).left_bgr.shape == (H, W, 3)
    assert fake.released and not cam.is_connected
    with pytest.raises(DeviceNotConnected):
        cam.grab(0.1)


def _too_old(cam: OpenCVStereoCamera, max_age_s: float) -> bool:
    try:
        cam.read_latest(max_age_s)
    except DeviceTimeout:
        return True
    return False


def test_opencv_two_devices_grab_then_retrieve(calib_file: Path) -> None:
    left, right = FakeCapture((H, W, 3)), FakeCapture((H, W, 3))
    cam = opencv_camera(calib_file, {"/dev/video0": left, "/dev/video2": right},
                        device="/dev/video0", right_device="/dev/video2")
    with cam:
        frame = cam.grab(2.0)
    assert frame.left_bgr.shape == frame.right_bgr.shape == (H, W, 3)
    assert left.count > 0 and right.count > 0 and left.released and right.released


def test_opencv_failing_device_counts_as_disconnected_then_recovers(calib_file: Path) -> None:
    fake = FakeCapture((H, 2 * W, 3), fps=1000)
    cam = opencv_camera(calib_file, {0: fake}, max_consecutive_failures=5)
    with cam:
        cam.grab(2.0)
        fake.broken.set()
        wait_for(lambda: not cam.is_connected, timeout_s=5.0, what="failing device seen as disconnected")
        with pytest.raises(DeviceNotConnected):
            cam.grab(0.1)
        fake.broken.clear()
        wait_for(lambda: cam.is_connected, timeout_s=5.0, what="device back")
        cam.grab(2.0)
    assert cam.dropped_reads >= 5


def test_opencv_refuses_unopened_devices_and_wrong_sizes(calib_file: Path, tmp_path: Path) -> None:
    closed = FakeCapture((H, 2 * W, 3), opened=False)
    with pytest.raises(DeviceNotConnected, match="cannot be opened"):
        opencv_camera(calib_file, {0: closed}).connect()
    assert closed.released
    wrong = FakeCapture((H, 2 * W + 20, 3))
    with opencv_camera(calib_file, {0: wrong}) as cam, pytest.raises(DeviceError, match="calibration is for"):
        cam.grab(2.0)
    with pytest.raises(DeviceError, match="calibration"):
        opencv_camera(tmp_path / "missing.json", {0: FakeCapture((H, 2 * W, 3))}).connect()


# ------------------------------------------------------------------------------------------
# sim, against a fake sim HTTP server speaking the same bytes


class FakeSim:
    """``GET /healthz`` and ``GET /v1/camera/stereo`` like the sim service; switchable faults."""

    def __init__(self) -> None:
        self.mode = "ok"
        self.release = threading.Event()
        self.count = 0
        sim = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802
                if self.path == "/healthz":
                    self._send(200, b'{"status":"ok"}', "application/json")
                elif self.path == FRAME_PATH:
                    sim.count += 1
                    if sim.mode == "error":
                        body = b'{"error":{"code":"device_error","message":"renderer crashed"}}'
                        self._send(503, body, "application/json")
                    elif sim.mode == "garbage":
                        self._send(200, b"not a wire message", "application/octet-stream")
                    elif sim.mode == "slow":
                        sim.release.wait(10)
                        self._send(200, sim.frame(sim.count), "application/octet-stream")
                    else:
                        self._send(200, sim.frame(sim.count), "application/octet-stream")
                else:
                    self._send(404, b"{}", "application/json")

            def _send(self, status: int, body: bytes, ctype: str) -> None:
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", ctype)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (the timeout test)

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), name="fake sim", daemon=True)
        self.thread.start()

    @staticmethod
    def frame(n: int) -> bytes:
        left, right = pair(n)
        info = StereoFrameInfo(frame_id=f"sim-{n}", captured_at=datetime.now(UTC), calibration=CALIB,
                               camera_pose=CameraPose(x_m=0.5, y_m=0.3, z_m=0.6))
        return encode(info, images={"left_bgr": EncodedImage(left), "right_bgr": EncodedImage(right)})

    def close(self) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def fake_sim() -> Iterator[FakeSim]:
    sim = FakeSim()
    yield sim
    sim.close()


def test_sim_camera_decodes_the_sim_frame(fake_sim: FakeSim) -> None:
    with SimStereoCamera(SimCameraConfig(url=fake_sim.url)) as cam:
        assert cam.is_connected and cam.calibration is None
        frame = cam.grab(5.0)
        left, right = pair(1)
        np.testing.assert_array_equal(frame.left_bgr, left)  # PNG is lossless
        np.testing.assert_array_equal(frame.right_bgr, right)
        assert frame.frame_id == "sim-1" and frame.calibration == CALIB == cam.calibration
        assert frame.camera_pose == CameraPose(x_m=0.5, y_m=0.3, z_m=0.6)
        assert cam.grab(5.0).frame_id == "sim-2"


def test_sim_camera_faults(fake_sim: FakeSim) -> None:
    with SimStereoCamera(SimCameraConfig(url=fake_sim.url)) as cam:
        fake_sim.mode = "error"
        with pytest.raises(DeviceError, match="503: renderer crashed"):
            cam.grab(5.0)
        fake_sim.mode = "garbage"
        with pytest.raises(DeviceError, match="malformed frame"):
            cam.grab(5.0)
        fake_sim.mode = "slow"
        with pytest.raises(DeviceTimeout, match="within 0.2 s"):
            cam.grab(0.2)
        fake_sim.release.set()
        fake_sim.mode = "ok"
        assert cam.is_connected
        cam.grab(5.0)
        fake_sim.close()  # the sim goes away
        with pytest.raises(DeviceNotConnected):
            cam.grab(2.0)
        assert not cam.is_connected


def test_sim_camera_connect_fails_without_a_sim() -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cam = SimStereoCamera(SimCameraConfig(url=f"http://127.0.0.1:{port}", connect_timeout_s=0.5))
    with pytest.raises(DeviceNotConnected, match="not reachable"):
        cam.connect()
    assert not cam.is_connected
    cam.close()


# ------------------------------------------------------------------------------------------


def test_factory_builds_each_driver_by_name(tmp_path: Path, calib_file: Path) -> None:
    adapter: TypeAdapter[object] = TypeAdapter(CameraConfig)
    configs = {
        "sim": adapter.validate_python({"driver": "sim", "url": "http://127.0.0.1:1"}),
        "files": adapter.validate_python({"driver": "files", "folder": str(tmp_path)}),
        "opencv": adapter.validate_python({"driver": "opencv", "calibration_path": str(calib_file)}),
    }
    kinds = {"sim": SimStereoCamera, "files": FilesStereoCamera, "opencv": OpenCVStereoCamera}
    for name, config in configs.items():
        cam = make_camera(config)  # type: ignore[arg-type]
        assert isinstance(cam, kinds[name]) and isinstance(cam, StereoCamera)
        assert cam.driver == name and not cam.is_connected
    with pytest.raises(ValueError):
        adapter.validate_python({"driver": "webcam"})
