"""``python -m services.perception``: the perception service under uvicorn, configured from the environment."""

from __future__ import annotations

import sys

from services.perception.app import create_app
from services.perception.settings import PerceptionSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("perception", PerceptionSettings, create_app)


if __name__ == "__main__":
    sys.exit(main())
