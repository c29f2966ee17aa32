"""Stereo camera drivers behind one small base (`StereoCamera`), chosen by name.

``make_camera(config)`` imports only the driver it builds: ``sim`` (the sim service over HTTP),
``files`` (a folder of stereo pairs, replayed in a loop), ``opencv`` (a UVC stereo camera).
"""

from __future__ import annotations

from services.perception.cameras.camera import StereoCamera, StereoFrame, rectify_pair
from services.perception.cameras.configs import (
    CameraConfig,
    FilesCameraConfig,
    OpenCVCameraConfig,
    SimCameraConfig,
)
from shared.errors import BadInput

__all__ = [
    "CAMERA_DRIVERS",
    "CameraConfig",
    "FilesCameraConfig",
    "OpenCVCameraConfig",
    "SimCameraConfig",
    "StereoCamera",
    "StereoFrame",
    "make_camera",
    "rectify_pair",
]

CAMERA_DRIVERS = ("sim", "files", "opencv")


def make_camera(config: SimCameraConfig | FilesCameraConfig | OpenCVCameraConfig) -> StereoCamera:
    """The driver for `config` (not connected yet); the driver module is imported here."""
    if isinstance(config, SimCameraConfig):
        from services.perception.cameras.sim import SimStereoCamera

        return SimStereoCamera(config)
    if isinstance(config, FilesCameraConfig):
        from services.perception.cameras.files import FilesStereoCamera

        return FilesStereoCamera(config)
    if isinstance(config, OpenCVCameraConfig):
        from services.perception.cameras.opencv import OpenCVStereoCamera

        return OpenCVStereoCamera(config)
    raise BadInput(f"unknown camera config {type(config).__name__}; drivers: {', '.join(CAMERA_DRIVERS)}")
