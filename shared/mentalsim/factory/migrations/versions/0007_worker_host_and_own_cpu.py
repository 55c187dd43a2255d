"""each worker stores its host's identity and its own CPU, so the load gate of every worker on
that host counts the others as own work (issue 15, item 1)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-20 12:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("workers", sa.Column("host_id", sa.String(64), nullable=True))
    op.add_column("workers", sa.Column("own_cpu", sa.Float(), nullable=True))
    op.create_index("ix_workers_host_id", "workers", ["host_id"])


def downgrade() -> None:
    op.drop_index("ix_workers_host_id", "workers")
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("own_cpu")
        batch.drop_column("host_id")
