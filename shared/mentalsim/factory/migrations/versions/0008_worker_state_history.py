"""each state change of a worker is kept (worker, state, at), so the dashboard can show the
night's history of working, paused for load and outside the window (issue 17, item 3); jobs
get an index on finished_at, which the history's throughput per 10 minutes reads

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-23 16:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "worker_states",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("worker", sa.String(200), nullable=False),
        sa.Column("state", sa.String(20), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_worker_states_worker_at", "worker_states", ["worker", "at"])
    op.create_index("ix_worker_states_at", "worker_states", ["at"])
    op.create_index("ix_jobs_finished_at", "jobs", ["finished_at"])


def downgrade() -> None:
    op.drop_index("ix_jobs_finished_at", "jobs")
    op.drop_index("ix_worker_states_at", "worker_states")
    op.drop_index("ix_worker_states_worker_at", "worker_states")
    op.drop_table("worker_states")
