"""The model registry in the site's database (`services.trainer.registry_db`): versions with their
ONNX bytes, the aliases and version counter, every champion change, the gate's decisions.

Decisions and champion changes are append-only and versions immutable: triggers refuse the
writes that would rewrite them, on SQLite and on PostgreSQL alike. (A later migration that has
alembic's batch mode copy one of these tables on SQLite must create its triggers again.)

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

# (table, refused statements)
_GUARDED = (("gate_decisions", ("UPDATE", "DELETE")), ("champion_changes", ("UPDATE", "DELETE")),
            ("model_versions", ("UPDATE",)))


def upgrade() -> None:
    op.create_table(
        "registry_models",
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("last_version", sa.Integer, nullable=False),
        sa.Column("champion", sa.Integer, nullable=True),
        sa.Column("challenger", sa.Integer, nullable=True),
        sa.Column("release_sequence", sa.BigInteger, nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "model_versions",
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("version", sa.Integer, primary_key=True),
        sa.Column("manifest_json", sa.Text, nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("model_onnx", sa.LargeBinary, nullable=False),
        sa.Column("evaluation_json", sa.Text, nullable=True),
        sa.Column("registered_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("registered_by", sa.String(255), nullable=True),
    )
    op.create_table(
        "champion_changes",
        sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("action", sa.String(16), nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("previous", sa.Integer, nullable=True),
        sa.Column("reason", sa.Text, nullable=True),
        sa.Column("sequence", sa.BigInteger, nullable=True),
        sa.Column("by", sa.String(255), nullable=True),
    )
    op.create_index("ix_champion_changes_name", "champion_changes", ["name"])
    op.create_table(
        "gate_decisions",
        sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("version", sa.Integer, nullable=True),
        sa.Column("entry_json", sa.Text, nullable=False),
        sa.Column("recorded_by", sa.String(255), nullable=True),
    )
    op.create_index("ix_gate_decisions_name", "gate_decisions", ["name"])
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        op.execute(
            "CREATE FUNCTION leafgrasp_refuse_rewrite() RETURNS trigger LANGUAGE plpgsql AS $$ "
            "BEGIN RAISE EXCEPTION '%: % refused (append-only / immutable)', TG_TABLE_NAME, TG_OP; END $$"
        )
    for table, statements in _GUARDED:
        for statement in statements:
            name = f"{table}_no_{statement.lower()}"
            if dialect == "postgresql":
                op.execute(f"CREATE TRIGGER {name} BEFORE {statement} ON {table} "
                           "FOR EACH ROW EXECUTE FUNCTION leafgrasp_refuse_rewrite()")
            else:
                op.execute(f"CREATE TRIGGER {name} BEFORE {statement} ON {table} "
                           f"BEGIN SELECT RAISE(ABORT, '{table}: {statement} refused (append-only / immutable)'); END")
        if dialect == "postgresql" and "DELETE" in statements:
            op.execute(f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
                       "FOR EACH STATEMENT EXECUTE FUNCTION leafgrasp_refuse_rewrite()")


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    for table, statements in _GUARDED:
        for statement in statements:
            op.execute(f"DROP TRIGGER IF EXISTS {table}_no_{statement.lower()}"
                       + (f" ON {table}" if dialect == "postgresql" else ""))
        if dialect == "postgresql" and "DELETE" in statements:
            op.execute(f"DROP TRIGGER IF EXISTS {table}_no_truncate ON {table}")
    if dialect == "postgresql":
        op.execute("DROP FUNCTION IF EXISTS leafgrasp_refuse_rewrite()")
    op.drop_index("ix_gate_decisions_name", "gate_decisions")
    op.drop_table("gate_decisions")
    op.drop_index("ix_champion_changes_name", "champion_changes")
    op.drop_table("champion_changes")
    op.drop_table("model_versions")
    op.drop_table("registry_models")
