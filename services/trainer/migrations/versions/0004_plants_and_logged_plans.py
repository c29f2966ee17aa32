"""Issue 11: samples know their plant (splits and hold-outs per plant, not per camera frame), their
validation, propensity and the outcome's reason; a plan's candidates that were not executed are kept
beside the executed one, so the gate's off-policy estimate can replay another policy on the plan.

Rows stored before say NULL: the trainer falls back to the scene as the plant and leaves those
plans out of the off-policy estimate (their candidate set is unknown).

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("plant_id", sa.String(255), nullable=True))
        batch.add_column(sa.Column("validated", sa.Boolean, nullable=True))
        batch.add_column(sa.Column("propensity", sa.Float, nullable=True))
        batch.add_column(sa.Column("reason", sa.String(64), nullable=True))
    op.create_table(
        "plan_candidates",
        sa.Column("sample_id", sa.String(255), primary_key=True),
        sa.Column("gantry_id", sa.String(64), nullable=False),
        sa.Column("plan_id", sa.String(128), nullable=False),
        sa.Column("plant_id", sa.String(255), nullable=True),
        sa.Column("scene_id", sa.String(255), nullable=False),
        sa.Column("candidate_index", sa.Integer, nullable=False),
        sa.Column("geometric", sa.Float, nullable=False),
        sa.Column("validated", sa.Boolean, nullable=True),
        sa.Column("propensity", sa.Float, nullable=True),
        sa.Column("patch", sa.LargeBinary, nullable=False),
        sa.Column("stored_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_plan_candidates_plan_id", "plan_candidates", ["plan_id"])


def downgrade() -> None:
    op.drop_index("ix_plan_candidates_plan_id", "plan_candidates")
    op.drop_table("plan_candidates")
    with op.batch_alter_table("samples") as batch:
        for name in ("reason", "propensity", "validated", "plant_id"):
            batch.drop_column(name)
