"""``python -m services.ops``: the ops API and dashboard on its configured host and port (8100)."""

from __future__ import annotations

import sys

from services.ops.app import create_app
from services.ops.config import OpsSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("ops", OpsSettings, create_app)


if __name__ == "__main__":
    sys.exit(main())
