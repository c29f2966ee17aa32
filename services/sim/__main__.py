"""``python -m services.sim``: the digital twin of one gantry on its configured host and port.

Settings come from ``LEAFGRASP_SIM_*`` / ``LEAFGRASP_*`` environment variables
(`services.sim.config.SimSettings`); the emulators' serial ports appear as symlinks at
``LEAFGRASP_SIM_GANTRY_LINK`` / ``LEAFGRASP_SIM_GRIPPER_LINK`` (default under the data dir).
"""

from __future__ import annotations

import sys

from services.sim.app import create_app
from services.sim.config import SimSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("sim", SimSettings, create_app, thread_budget_before_app=True)


if __name__ == "__main__":
    sys.exit(main())
