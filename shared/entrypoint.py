"""What every ``python -m services.<name>`` does: settings, logging, thread budget, uvicorn.

One place so that the five services fail alike on bad configuration (exit status 2 and one
``<service>: invalid settings: …`` line on stderr instead of a traceback) and start alike.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import TypeVar

from pydantic import ValidationError
from starlette.types import ASGIApp

from shared.http import serve
from shared.logging_setup import configure_logging
from shared.settings import ServiceSettings
from shared.threads import apply_thread_budget

__all__ = ["EXIT_INVALID_SETTINGS", "run_service"]

log = logging.getLogger(__name__)

EXIT_INVALID_SETTINGS = 2

S = TypeVar("S", bound=ServiceSettings)


def run_service(
    service: str,
    settings_type: type[S],
    create_app: Callable[[S], ASGIApp],
    *,
    thread_budget_before_app: bool = False,
) -> int:
    """Read `settings_type` from the environment, configure logging for `service`, build the
    app and serve it until SIGTERM/SIGINT; returns the process exit status.

    Every app applies its thread budget in its lifespan; `thread_budget_before_app` applies it
    once more before the app is even built, for services whose construction or imports may
    start native thread pools (torch, OpenMP) that read the budget only when they start.
    """
    try:
        settings = settings_type()
    except ValidationError as exc:
        print(f"{service}: invalid settings: {exc}", file=sys.stderr)
        return EXIT_INVALID_SETTINGS
    configure_logging(service, json=settings.log_json, level=settings.log_level)
    if thread_budget_before_app:
        apply_thread_budget(settings.threads)
    log.info("%s on %s:%d, data in %s", service, settings.http_host, settings.http_port, settings.data_dir)
    app = create_app(settings)
    serve(app, settings.http_host, settings.http_port, log_level=settings.log_level)
    # A service that refused to go on (e.g. motion seeing its gantry id taken) sets its status.
    svc = getattr(getattr(app, "state", None), "service", None)
    status = getattr(svc, "exit_status", None)
    if isinstance(status, int) and status != 0:
        print(f"{service}: {getattr(svc, 'refusal', None) or 'refused to run'}", file=sys.stderr)
        return status
    return 0
