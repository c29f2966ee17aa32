"""``python -m services.trainer``: the trainer service (settings from ``LEAFGRASP_TRAINER_*``, see settings.py)."""

from __future__ import annotations

import sys

from services.trainer.app import create_app
from services.trainer.settings import TrainerSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    # Before torch or onnxruntime start their pools: the budget covers OpenMP/BLAS/OpenCV too.
    return run_service("trainer", TrainerSettings, create_app, thread_budget_before_app=True)


if __name__ == "__main__":
    sys.exit(main())
