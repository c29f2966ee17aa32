"""Process-wide logging: JSON lines for collectors, or a compact human format, on stderr.

Extras passed with ``log.info("plan chosen", extra={"cycle_id": cid})`` become JSON fields (or
``key=value`` suffixes in the compact format).
"""

from __future__ import annotations

import json as _json
import logging
import sys
from datetime import UTC, datetime
from typing import Any, TextIO

__all__ = ["CompactFormatter", "JsonFormatter", "configure_logging"]

_OURS = "_leafgrasp_handler"
# Attributes every LogRecord has; anything else on a record came in through `extra=`.
_STANDARD_ATTRS = frozenset(
    vars(logging.LogRecord("", logging.INFO, "", 0, "", None, None)).keys()
    | {"message", "asctime", "taskName"}
)


def _extras(record: logging.LogRecord) -> dict[str, Any]:
    return {k: v for k, v in vars(record).items() if k not in _STANDARD_ATTRS and not k.startswith("_")}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, service, logger, message, extras, exc."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "service": self.service,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in _extras(record).items():
            entry.setdefault(key, value)
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            entry["stack"] = self.formatStack(record.stack_info)
        # default=str: an extra that JSON cannot hold must not lose the whole line.
        return _json.dumps(entry, default=str, ensure_ascii=False)


class CompactFormatter(logging.Formatter):
    """``12:03:04.123 I grasp shared.wire: message key=value``."""

    def __init__(self, service: str) -> None:
        super().__init__(
            "%(asctime)s.%(msecs)03d %(levelname).1s " + service + " %(name)s: %(message)s",
            datefmt="%H:%M:%S",
        )

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        extras = _extras(record)
        if not extras:
            return text
        first, sep, rest = text.partition("\n")  # keep extras on the message line, before a traceback
        suffix = " ".join(f"{k}={v}" for k, v in extras.items())
        return f"{first} {suffix}{sep}{rest}"


def configure_logging(
    service: str, json: bool = False, level: int | str = logging.INFO, stream: TextIO | None = None
) -> None:
    """Route every logger to one stderr handler for `service`; safe to call more than once."""
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler.setFormatter(JsonFormatter(service) if json else CompactFormatter(service))
    setattr(handler, _OURS, True)
    root = logging.getLogger()
    # Replace only our own earlier handler: others (pytest's capture) stay.
    for old in [h for h in root.handlers if getattr(h, _OURS, False)]:
        root.removeHandler(old)
        old.close()
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    # uvicorn's loggers carry their own handlers unless told otherwise; send them through ours.
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
