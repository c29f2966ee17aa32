"""The perception service's HTTP edge (FastAPI on 8101) and lifespan; the Zenoh side is `service.py`.

Routes: ``POST /v1/perceive`` (multipart ``left``, ``right`` image files and a ``calibration``
JSON form field → SceneInfo), ``GET /v1/scenes/latest`` (SceneInfo), ``GET
/v1/scenes/latest/image`` (PNG overlay, with the grasp of that scene's plan when grasp published
one), ``GET /v1/camera``, plus ``/healthz``, ``/readyz`` (Zenoh session + camera connected) and
``/metrics``.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, FastAPI, File, Form, Query, UploadFile
from fastapi.responses import Response

from services.perception.cameras import StereoCamera
from services.perception.pipeline import Perception
from services.perception.service import CameraStatus, PayloadTooLarge, PerceptionService
from services.perception.settings import PerceptionSettings
from shared.http import (
    ErrorBody,
    json_response,
    new_registry,
    require_token,
    service_app,
)
from shared.scene import SceneInfo

__all__ = ["create_app", "json_response"]

_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody, "description": "No scene yet"}}
_UPLOAD_ERRORS: dict[int | str, dict[str, Any]] = {
    413: {"model": ErrorBody, "description": "An image is too large"},
    422: {"model": ErrorBody, "description": "Unreadable images or calibration, or sizes that disagree"},
}


async def _read_limited(upload: UploadFile, name: str, limit: int) -> bytes:
    data = await upload.read(limit + 1)
    if len(data) > limit:
        raise PayloadTooLarge(f"{name} image is larger than {limit} bytes")
    return data


def create_app(
    settings: PerceptionSettings | None = None,
    *,
    camera: StereoCamera | None = None,
    perception: Perception | None = None,
) -> FastAPI:
    """The perception service app; settings from the environment unless given."""
    settings = settings if settings is not None else PerceptionSettings()
    registry = new_registry()
    service = PerceptionService(settings, registry, camera=camera, perception=perception)

    app = service_app(title="LeafGrasp perception service",
                      summary="Stereo camera, depth, leaf instances and per-leaf 3D models of one gantry",
                      service=service, threads=settings.threads, registry=registry, api_token=settings.api_token,
                      # Two images at their cap plus the calibration and multipart framing.
                      max_body_bytes=2 * settings.max_upload_bytes + 1024 * 1024)
    auth = [Depends(require_token(settings.api_token))]

    @app.post(
        "/v1/perceive", response_model=SceneInfo, dependencies=auth, responses=_UPLOAD_ERRORS, tags=["perceive"]
    )
    async def perceive(
        left: Annotated[UploadFile, File(description="left rectified image, PNG or JPEG")],
        right: Annotated[UploadFile, File(description="right rectified image, PNG or JPEG")],
        calibration: Annotated[
            str, Form(max_length=100_000, description="calibration JSON (CONTRACTS.md), rectified or not")
        ],
        cycle_id: Annotated[str | None, Form(max_length=128)] = None,
        plant_id: Annotated[str | None, Form(max_length=128)] = None,
        publish: Annotated[
            bool, Query(description="also publish the LeafScene on …/perception/scene (grasp plans on it)")
        ] = False,
    ) -> Response:
        """Perceive an uploaded stereo pair: the scene's leaves and timings."""
        limit = settings.max_upload_bytes
        left_data = await _read_limited(left, "left", limit)
        right_data = await _read_limited(right, "right", limit)
        scene = await service.perceive_upload(
            left_data, right_data, calibration, publish=publish, cycle_id=cycle_id, plant_id=plant_id
        )
        return json_response(scene.info)

    @app.get("/v1/scenes/latest", response_model=SceneInfo, responses=_NOT_FOUND, tags=["scenes"])
    async def latest_scene() -> Response:
        """The latest captured (or published) scene: leaves, calibration, timings."""
        return json_response(service.latest_scene_info())

    @app.get(
        "/v1/scenes/latest/image",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}, "description": "PNG overlay"}, **_NOT_FOUND},
        tags=["scenes"],
    )
    async def latest_scene_image() -> Response:
        """Leaf instances and stems beside the depth map, with the chosen grasp drawn when grasp
        has published a plan for this scene."""
        return Response(await service.latest_scene_png(), media_type="image/png")

    @app.get("/v1/camera", response_model=CameraStatus, tags=["camera"])
    async def camera_status() -> Response:
        """The camera driver, whether it is connected, its calibration and the last frame's age."""
        return json_response(service.camera_status())

    return app
