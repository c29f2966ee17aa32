"""The site dataset's schema, brought to the newest alembic revision on open (SQLite and PostgreSQL).

Two trainers may open one PostgreSQL database at once: the upgrade runs under a transaction-level
advisory lock, so one migrates and the other finds the work done. A SQLite file made before the
migrations existed (by ``create_all``) is stamped as revision 0001 first, then upgraded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Engine

__all__ = ["MIGRATION_LOCK_KEY", "current_revision", "head_revision", "upgrade"]

log = logging.getLogger(__name__)

MIGRATIONS = Path(__file__).with_name("migrations")
# pg advisory lock keys are one bigint namespace per database: ours start with "LG" (0x4C47).
MIGRATION_LOCK_KEY = 0x4C47_0001


def _config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    return cfg


def head_revision() -> str:
    head = ScriptDirectory.from_config(_config()).get_current_head()
    assert head is not None
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine) -> str:
    """Migrate to head; returns the revision now in force."""
    cfg = _config()
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK_KEY})
        cfg.attributes["connection"] = conn
        tables = set(sa.inspect(conn).get_table_names())
        if "samples" in tables and "alembic_version" not in tables:
            log.warning("site dataset made before migrations: stamping it as revision 0001")
            command.stamp(cfg, "0001")
        before = MigrationContext.configure(conn).get_current_revision()
        command.upgrade(cfg, "head")
        after = MigrationContext.configure(conn).get_current_revision()
    if before != after:
        log.info("site dataset schema %s -> %s", before or "empty", after)
    return after or head_revision()
