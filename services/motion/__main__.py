"""``python -m services.motion``: the motion service on its configured host and port.

Settings come from ``LEAFGRASP_MOTION_*`` / ``LEAFGRASP_*`` environment variables
(`services.motion.config.MotionSettings`).
"""

from __future__ import annotations

import sys

from services.motion.app import create_app
from services.motion.config import MotionSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("motion", MotionSettings, create_app, thread_budget_before_app=True)


if __name__ == "__main__":
    sys.exit(main())
