"""cancelled runs and the run that supersedes one: the one-run-per-interval rule becomes a
unique index over the runs that are not cancelled; the settings operator's applied secret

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

NOT_CANCELLED = sa.text("status <> 'cancelled'")


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:  # SQLite: the table is copied anew
        batch.drop_constraint("uq_runs_interval", type_="unique")
        batch.add_column(sa.Column("superseded_by", sa.Integer(), nullable=True))
    op.create_index("uq_runs_interval", "runs", ["feeder_id", "interval_start"], unique=True,
                    sqlite_where=NOT_CANCELLED, postgresql_where=NOT_CANCELLED)
    with op.batch_alter_table("clients") as batch:
        batch.add_column(sa.Column("settings_secret_hash", sa.String(length=128),
                                   nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("clients") as batch:
        batch.drop_column("settings_secret_hash")
    op.drop_index("uq_runs_interval", table_name="runs")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("superseded_by")
        batch.create_unique_constraint("uq_runs_interval", ["feeder_id", "interval_start"])
