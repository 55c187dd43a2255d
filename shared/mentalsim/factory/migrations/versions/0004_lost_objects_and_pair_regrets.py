"""lost objects of each sample, pairwise regrets of each variant

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 18:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("samples") as table:
        table.add_column(sa.Column("lost", sa.JSON(), nullable=True))
    with op.batch_alter_table("features") as table:
        table.add_column(sa.Column("pair_regret", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("features") as table:
        table.drop_column("pair_regret")
    with op.batch_alter_table("samples") as table:
        table.drop_column("lost")
