"""one champion per object set: a partial unique index on models

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13 14:40:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

_CHAMPION = sa.text("status = 'champion'")


def upgrade() -> None:
    op.create_index(
        "uq_models_one_champion",
        "models",
        ["object_set"],
        unique=True,
        sqlite_where=_CHAMPION,
        postgresql_where=_CHAMPION,
    )


def downgrade() -> None:
    op.drop_index("uq_models_one_champion", table_name="models")
