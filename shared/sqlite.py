"""SQLite connections as the services use them: WAL, autocommit, usable from worker threads.

WAL lets readers (HTTP routes, exports) run beside the one writer without blocking it;
``isolation_level=None`` means no implicit transactions (multi-statement writes say BEGIN);
callers serialise access with their own lock (``check_same_thread=False``).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Literal

__all__ = ["open_wal"]


def open_wal(
    path: Path,
    *,
    synchronous: Literal["NORMAL", "FULL"] = "NORMAL",
    busy_timeout_s: float = 5.0,
    foreign_keys: bool = False,
) -> sqlite3.Connection:
    """Open (creating its folder) a WAL-mode database. ``synchronous="FULL"`` where a committed
    row must survive a power cut, not only a crash (labels); NORMAL elsewhere."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=busy_timeout_s)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute(f"PRAGMA synchronous={synchronous}")
    db.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
    if foreign_keys:
        db.execute("PRAGMA foreign_keys=ON")
    return db
