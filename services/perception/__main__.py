"""``python -m services.perception``: the perception service under uvicorn, configured from the environment."""

from __future__ import annotations

import sys

from pydantic import ValidationError

from services.perception.app import create_app
from services.perception.settings import PerceptionSettings
from shared.http import serve
from shared.logging_setup import configure_logging

__all__ = ["main"]


def main() -> int:
    try:
        settings = PerceptionSettings()
    except ValidationError as exc:
        print(f"perception: invalid settings: {exc}", file=sys.stderr)
        return 2
    configure_logging("perception", json=settings.log_json, level=settings.log_level)
    serve(create_app(settings), settings.http_host, settings.http_port, log_level=settings.log_level)
    return 0


if __name__ == "__main__":
    sys.exit(main())
