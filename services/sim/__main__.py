"""``python -m services.sim``: the digital twin of one gantry on its configured host and port.

Settings come from ``LEAFGRASP_SIM_*`` / ``LEAFGRASP_*`` environment variables
(`services.sim.config.SimSettings`); the emulators' serial ports appear as symlinks at
``LEAFGRASP_SIM_GANTRY_LINK`` / ``LEAFGRASP_SIM_GRIPPER_LINK`` (default under the data dir).
"""

from __future__ import annotations

from services.sim.app import create_app
from services.sim.config import SimSettings
from shared.http import serve
from shared.logging_setup import configure_logging
from shared.threads import apply_thread_budget

__all__ = ["main"]


def main() -> None:
    settings = SimSettings()
    configure_logging("sim", json=settings.log_json, level=settings.log_level)
    apply_thread_budget(settings.threads)
    serve(create_app(settings), settings.http_host, settings.http_port, log_level=settings.log_level)


if __name__ == "__main__":
    main()
