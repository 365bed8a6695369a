"""the market clock: fallback attempts and the centralized check of each run; suspension

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

import app.models

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("attempts", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("centralized_check", sa.JSON(), nullable=True))
    op.create_table(
        "market_state",
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("suspended", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("changed_at", app.models.UtcDateTime(), nullable=False),
        sa.Column("changed_by", sa.String(length=100), nullable=False),
        sa.PrimaryKeyConstraint("feeder_id"),
    )


def downgrade() -> None:
    op.drop_table("market_state")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_column("centralized_check")
        batch_op.drop_column("attempts")
