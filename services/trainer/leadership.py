"""Which of the site's trainers leads: a PostgreSQL session advisory lock, held on a connection of
its own for as long as the leader lives.

Only the leader pulls samples, trains and releases; a standby tries for the lock every
`retry_s` and takes over when the leader's session ends (the server drops a dead process's
connection, and its locks with it, at once). Each takeover appends a term to the ``leaders``
table. A SQLite dataset is one machine's: its only trainer leads from the start.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from services.trainer.site_dataset import leaders

__all__ = ["LEADER_LOCK_KEY", "Leadership", "LeadershipState"]

log = logging.getLogger(__name__)

# One bigint namespace per database; "LG" (0x4C47) then 2: the trainers' leadership.
LEADER_LOCK_KEY = 0x4C47_0002


@dataclass(frozen=True)
class LeadershipState:
    role: Literal["leader", "standby"]
    holder: str
    term: int | None
    since: datetime | None
    backend: str


class Leadership:
    def __init__(self, engine: Engine, holder: str, *, retry_s: float = 1.0) -> None:
        self.engine = engine
        self.holder = holder
        self.retry_s = retry_s
        self.exclusive = engine.dialect.name == "postgresql"
        self._conn: Connection | None = None
        self.term: int | None = None
        self.since: datetime | None = None
        self.leading = asyncio.Event()

    @property
    def state(self) -> LeadershipState:
        return LeadershipState("leader" if self.leading.is_set() else "standby", self.holder, self.term,
                               self.since, self.engine.dialect.name)

    def _try_lock(self) -> bool:
        """One try (worker thread). The connection that took the lock stays open: the lock lives with it."""
        conn = self.engine.connect()
        try:
            got = bool(conn.execute(sa.text("SELECT pg_try_advisory_lock(:k)"), {"k": LEADER_LOCK_KEY}).scalar())
            conn.commit()
        except Exception:
            conn.close()
            raise
        if not got:
            conn.close()
            return False
        self._conn = conn
        return True

    def _alive(self) -> bool:
        conn = self._conn
        if conn is None:
            return False
        try:
            conn.execute(sa.text("SELECT 1"))
            conn.commit()
            return True
        except sa.exc.DBAPIError:
            return False

    def _record_term(self) -> tuple[int, datetime]:
        now = datetime.now(UTC)
        with self.engine.begin() as conn:
            term = conn.execute(leaders.insert().values(holder=self.holder, since=now)).inserted_primary_key
        return int(term[0]) if term else 0, now

    async def run(self, on_lead: Callable[[], Awaitable[None]], on_lose: Callable[[], Awaitable[None]]) -> None:
        """Until cancelled: win the lock, `on_lead()`, watch the session; `on_lose()` if it breaks."""
        if not self.exclusive:
            self.term, self.since = await asyncio.to_thread(self._record_term)
            self.leading.set()
            log.info("site dataset on %s: this trainer leads (term %d)", self.engine.dialect.name, self.term)
            await on_lead()
            await asyncio.Event().wait()
        waited_since = asyncio.get_running_loop().time()
        try:
            while True:
                try:
                    got = await asyncio.to_thread(self._try_lock)
                except sa.exc.DBAPIError as exc:
                    log.warning("leadership: database unavailable (%s); retrying", exc.orig)
                    got = False
                if not got:
                    await asyncio.sleep(self.retry_s)
                    continue
                self.term, self.since = await asyncio.to_thread(self._record_term)
                self.leading.set()
                log.warning("this trainer (%s) now leads, term %d, after %.1f s as standby", self.holder,
                            self.term, asyncio.get_running_loop().time() - waited_since)
                await on_lead()
                while await asyncio.to_thread(self._alive):
                    await asyncio.sleep(self.retry_s)
                log.error("leadership lost: the lock's database session broke; standing by")
                self.leading.clear()
                await on_lose()
                await asyncio.to_thread(self._release)
                waited_since = asyncio.get_running_loop().time()
        finally:
            self.leading.clear()
            await asyncio.to_thread(self._release)

    def _release(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(sa.exc.DBAPIError):
                conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": LEADER_LOCK_KEY})
                conn.commit()
            with contextlib.suppress(sa.exc.DBAPIError):
                conn.close()
