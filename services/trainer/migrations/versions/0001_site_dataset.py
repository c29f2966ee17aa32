"""The site dataset as it was first shipped (created by `metadata.create_all` until alembic).

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "samples",
        sa.Column("sample_id", sa.String(255), primary_key=True),
        sa.Column("gantry_id", sa.String(64), nullable=False),
        sa.Column("gantry_cursor", sa.BigInteger, nullable=False),
        sa.Column("plan_id", sa.String(128), nullable=False),
        sa.Column("scene_id", sa.String(255), nullable=False),
        sa.Column("candidate_index", sa.Integer, nullable=False),
        sa.Column("chosen", sa.Boolean, nullable=False),
        sa.Column("label", sa.SmallInteger, nullable=False),
        sa.Column("outcome", sa.String(16), nullable=True),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("geometric", sa.Float, nullable=False),
        sa.Column("cnn", sa.Float, nullable=True),
        sa.Column("valid_depth_fraction", sa.Float, nullable=False),
        sa.Column("patch", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("stored_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_samples_gantry_id", "samples", ["gantry_id"])
    op.create_index("ix_samples_scene_id", "samples", ["scene_id"])
    op.create_table(
        "cursors",
        sa.Column("gantry_id", sa.String(64), primary_key=True),
        sa.Column("cursor", sa.BigInteger, nullable=False),
        sa.Column("samples_pulled", sa.BigInteger, nullable=False),
        sa.Column("duplicates", sa.BigInteger, nullable=False),
        sa.Column("unlabelled", sa.BigInteger, nullable=False),
        sa.Column("last_pull_at", sa.DateTime(timezone=True), nullable=True),
    )
    op.create_table(
        "meta",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("value", sa.String(1024), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("meta")
    op.drop_table("cursors")
    op.drop_index("ix_samples_scene_id", "samples")
    op.drop_index("ix_samples_gantry_id", "samples")
    op.drop_table("samples")
