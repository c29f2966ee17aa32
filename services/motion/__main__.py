"""``python -m services.motion``: the motion service on its configured host and port.

Settings come from ``LEAFGRASP_MOTION_*`` / ``LEAFGRASP_*`` environment variables
(`services.motion.config.MotionSettings`).
"""

from __future__ import annotations

from services.motion.app import create_app
from services.motion.config import MotionSettings
from shared.http import serve
from shared.logging_setup import configure_logging
from shared.threads import apply_thread_budget

__all__ = ["main"]


def main() -> None:
    settings = MotionSettings()
    configure_logging("motion", json=settings.log_json, level=settings.log_level)
    apply_thread_budget(settings.threads)
    serve(create_app(settings), settings.http_host, settings.http_port, log_level=settings.log_level)


if __name__ == "__main__":
    main()
