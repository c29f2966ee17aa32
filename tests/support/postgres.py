"""A fresh PostgreSQL database per test on the machine's server (127.0.0.1:5432, trust auth).

`LEAFGRASP_TEST_POSTGRES_URL` names the server's maintenance database (default
``postgresql+psycopg://postgres@127.0.0.1:5432/test``); each test gets its own database, dropped
afterwards, so tests never see each other's rows. No server: the PostgreSQL variants skip, saying so.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import sqlalchemy as sa

__all__ = ["ADMIN_URL", "fresh_database", "server_available"]

ADMIN_URL = os.environ.get("LEAFGRASP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def _admin() -> sa.Engine:
    return sa.create_engine(ADMIN_URL, isolation_level="AUTOCOMMIT", pool_pre_ping=True)


def server_available() -> str | None:
    """None when the server answers, else why not."""
    engine = _admin()
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
        return None
    except sa.exc.OperationalError as exc:
        return f"no PostgreSQL server at {sa.engine.make_url(ADMIN_URL).render_as_string()}: {exc.orig}"
    finally:
        engine.dispose()


@contextmanager
def fresh_database() -> Iterator[str]:
    """The URL of a new, empty database; dropped (connections and all) on exit."""
    name = f"leafgrasp_test_{uuid.uuid4().hex[:12]}"
    engine = _admin()
    try:
        with engine.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
        yield sa.engine.make_url(ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()
