"""Replays a folder of stereo pairs in the `--scenes` layout as a camera (looping by default)."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from services.perception.cameras.camera import StereoCamera, StereoFrame, rectify_pair
from services.perception.cameras.configs import FilesCameraConfig
from shared.calibration import StereoCalibration
from shared.errors import BadInput, DeviceError, DeviceNotConnected
from shared.scene_folders import load_stereo_input, scene_dirs

__all__ = ["FilesStereoCamera"]

log = logging.getLogger(__name__)


class FilesStereoCamera(StereoCamera):
    """Each `grab` returns the next scene folder's pair; after the last one it starts over
    (`loop`) or raises DeviceError ("no more frames")."""

    driver = "files"

    def __init__(self, config: FilesCameraConfig) -> None:
        super().__init__()
        self.config = config
        self._folders: list[Path] = []
        self._next = 0
        self._connected = False
        self._calibration: StereoCalibration | None = None
        self._lock = threading.Lock()

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def calibration(self) -> StereoCalibration | None:
        return self._calibration

    @property
    def folders(self) -> list[Path]:
        return list(self._folders)

    def connect(self) -> None:
        try:
            folders = scene_dirs(self.config.folder)
        except BadInput as exc:
            raise DeviceNotConnected(f"files camera: {exc.message}") from exc
        if not folders:
            raise DeviceNotConnected(
                f"files camera: {self.config.folder} holds no folder with left.png, right.png and calib.json"
            )
        with self._lock:
            self._folders, self._next = folders, 0
            self._connected = True
        log.info("files camera replays %d scene folders from %s", len(folders), self.config.folder)

    def close(self) -> None:
        self._connected = False

    def _grab(self, timeout_s: float) -> StereoFrame:
        with self._lock:
            if self._next >= len(self._folders):
                if not self.config.loop:
                    raise DeviceError(f"files camera: all {len(self._folders)} scene folders were replayed")
                self._next = 0
            folder = self._folders[self._next]
            self._next += 1
        try:
            stereo = load_stereo_input(folder / "left.png", folder / "right.png", folder / "calib.json")
        except BadInput as exc:
            raise DeviceError(f"files camera: scene {folder.name}: {exc.message}") from exc
        stamp, mono = self._stamp()
        left, right, calib = rectify_pair(stereo.left_bgr, stereo.right_bgr, stereo.calibration)
        self._calibration = calib
        return StereoFrame(left, right, calib, stamp, mono, camera_pose=None, source=folder.name)
