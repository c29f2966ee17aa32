"""The bridge's HTTP edge: ``GET /v1/bridge`` (its ROS 2 node, topics, keys and counts) beside
``/healthz``, ``/readyz`` (Zenoh connected, ROS 2 node declared) and ``/metrics``."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.responses import Response

from services.ros2_bridge.service import BridgeStatus, Ros2BridgeService
from services.ros2_bridge.settings import Ros2BridgeSettings
from shared.http import json_response, new_registry, service_app

__all__ = ["create_app"]


def create_app(settings: Ros2BridgeSettings | None = None, *, service: Ros2BridgeService | None = None) -> FastAPI:
    cfg = settings or Ros2BridgeSettings()
    svc = service or Ros2BridgeService(cfg, registry=new_registry())
    app = service_app(title="LeafGrasp ROS 2 bridge", summary="one gantry as ROS 2 topics over rmw_zenoh",
                      service=svc, threads=cfg.threads, registry=svc.registry)

    @app.get("/v1/bridge", response_model=BridgeStatus, tags=["bridge"])
    async def bridge_status() -> Response:
        """The ROS 2 node, its topics with their rmw_zenoh keys and counts, and the e-stop topic."""
        return json_response(svc.status())

    return app
