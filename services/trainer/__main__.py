"""``python -m services.trainer``: the trainer service (settings from ``LEAFGRASP_TRAINER_*``, see settings.py)."""

from __future__ import annotations

import logging
import sys

from pydantic import ValidationError

from services.trainer.app import create_app
from services.trainer.settings import TrainerSettings
from shared.http import serve
from shared.logging_setup import configure_logging
from shared.threads import apply_thread_budget

__all__ = ["main"]

log = logging.getLogger("services.trainer")


def main() -> int:
    try:
        settings = TrainerSettings()
    except ValidationError as exc:
        print(f"trainer settings are invalid:\n{exc}", file=sys.stderr)
        return 2
    configure_logging("trainer", json=settings.log_json, level=settings.log_level)
    # Before torch or onnxruntime start their pools: the budget covers OpenMP/BLAS/OpenCV too.
    apply_thread_budget(settings.threads)
    log.info("trainer on %s:%d, data in %s", settings.http_host, settings.http_port, settings.data_dir)
    serve(create_app(settings), settings.http_host, settings.http_port, log_level=settings.log_level)
    return 0


if __name__ == "__main__":
    sys.exit(main())
