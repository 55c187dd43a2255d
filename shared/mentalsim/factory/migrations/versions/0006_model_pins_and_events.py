"""a hand-chosen champion is pinned; every status change of a model is logged

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18 14:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # a plain ADD COLUMN (SQLite has it): a batch copy of "models" would drop the table that
    # evaluations reference, which SQLite's enforced foreign keys refuse on a populated database
    op.add_column(
        "models", sa.Column("pinned", sa.Boolean(), nullable=False, server_default=sa.false())
    )
    op.create_table(
        "model_events",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("version", sa.Integer(), sa.ForeignKey("models.version"), nullable=False),
        sa.Column("status", sa.String(10), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("actor", sa.String(200), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_model_events_version", "model_events", ["version"])


def downgrade() -> None:
    op.drop_index("ix_model_events_version", "model_events")
    op.drop_table("model_events")
    op.drop_column("models", "pinned")
