"""the field's protocols: the market's outbox (SSE, webhooks), OpenADR 3 subscriptions and
reports, participants' measured usage

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

import app.models

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "market_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("at", app.models.UtcDateTime(), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_market_events_feeder", "market_events", ["feeder_id", "id"])
    op.create_table(
        "oadr_subscriptions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("client_pk", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=True),
        sa.Column("client_name", sa.String(length=200), nullable=False),
        sa.Column("program_id", sa.String(length=128), nullable=True),
        sa.Column("object_operations", sa.JSON(), nullable=False),
        sa.Column("targets", sa.JSON(), nullable=True),
        sa.Column("created_at", app.models.UtcDateTime(), nullable=False),
        sa.Column("modified_at", app.models.UtcDateTime(), nullable=False),
        sa.ForeignKeyConstraint(["client_pk"], ["clients.id"]),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_oadr_subscriptions_feeder_id", "oadr_subscriptions", ["feeder_id"])
    op.create_index("ix_oadr_subscriptions_client_pk", "oadr_subscriptions", ["client_pk"])
    op.create_table(
        "oadr_reports",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("event_id", sa.String(length=128), nullable=False),
        sa.Column("body", sa.JSON(), nullable=False),
        sa.Column("created_at", app.models.UtcDateTime(), nullable=False),
        sa.Column("modified_at", app.models.UtcDateTime(), nullable=False),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_oadr_reports_feeder_id", "oadr_reports", ["feeder_id"])
    op.create_index("ix_oadr_reports_participant_id", "oadr_reports", ["participant_id"])
    op.create_table(
        "usage_measurements",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("interval_start", app.models.UtcDateTime(), nullable=False),
        sa.Column("energy_kwh", sa.Float(), nullable=False),
        sa.Column("report_id", sa.Integer(), nullable=False),
        sa.Column("created_at", app.models.UtcDateTime(), nullable=False),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"]),
        sa.ForeignKeyConstraint(["report_id"], ["oadr_reports.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_usage_lookup", "usage_measurements", ["participant_id",
                                                              "interval_start"])


def downgrade() -> None:
    op.drop_index("ix_usage_lookup", table_name="usage_measurements")
    op.drop_table("usage_measurements")
    op.drop_index("ix_oadr_reports_participant_id", table_name="oadr_reports")
    op.drop_index("ix_oadr_reports_feeder_id", table_name="oadr_reports")
    op.drop_table("oadr_reports")
    op.drop_index("ix_oadr_subscriptions_client_pk", table_name="oadr_subscriptions")
    op.drop_index("ix_oadr_subscriptions_feeder_id", table_name="oadr_subscriptions")
    op.drop_table("oadr_subscriptions")
    op.drop_index("ix_market_events_feeder", table_name="market_events")
    op.drop_table("market_events")
