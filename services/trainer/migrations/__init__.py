"""Alembic migrations of the site dataset (SQLite and PostgreSQL); run by `services.trainer.schema`."""
