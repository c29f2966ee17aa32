"""Alembic environment: always called with an open connection (`services.trainer.schema`), never
from a URL in an ini file, so the trainer's own engine settings (SQLite pragmas, pool) apply."""

from __future__ import annotations

from alembic import context

import services.trainer.registry_db  # noqa: F401 - its tables join the metadata
from services.trainer.site_dataset import metadata

connection = context.config.attributes.get("connection")
if connection is None:
    raise RuntimeError("run the site dataset's migrations through services.trainer.schema.upgrade()")

# Batch mode: SQLite can only alter a table by copying it; alembic does that for us there.
context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
