"""``python -m services.motion``: the motion service on its configured host and port.

Settings come from ``LEAFGRASP_MOTION_*`` / ``LEAFGRASP_*`` environment variables
(`services.motion.config.MotionSettings`).
"""

from __future__ import annotations

import sys

from fastapi import FastAPI

from services.motion.app import create_app
from services.motion.config import MotionSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def _create_process_app(settings: MotionSettings) -> FastAPI:
    app = create_app(settings)
    # A refusal found after start (a duplicate gantry id, seen once Zenoh connects) ends the
    # server as a SIGTERM would (without the signal, which uvicorn would re-raise at exit);
    # run_service then returns the service's exit status (2).
    def stop_serving() -> None:
        server = getattr(app.state, "server", None)
        if server is not None:
            server.should_exit = True

    app.state.service.on_fatal = stop_serving
    return app


def main() -> int:
    return run_service("motion", MotionSettings, _create_process_app, thread_budget_before_app=True)


if __name__ == "__main__":
    sys.exit(main())
