"""``python -m services.grasp``: the grasp service under uvicorn, configured from the environment."""

from __future__ import annotations

import sys

from services.grasp.app import create_app
from services.grasp.settings import GraspSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("grasp", GraspSettings, create_app)


if __name__ == "__main__":
    sys.exit(main())
