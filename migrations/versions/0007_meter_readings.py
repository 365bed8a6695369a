"""meter readings and baselines: a participant's baseline method (the operator's choice,
x_of_y for all so far); its imported and exported kWh per 5-minute interval, with
versions (a revision keeps the reading it replaces); OpenADR USAGE reports land there too
(the usage_measurements of revision 0006 become version-numbered readings of source
usage_report: the latest of an interval current, the earlier ones superseded)

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("baseline", sa.String(length=20), nullable=False,
                                   server_default="x_of_y"))
    op.create_table(
        "meter_readings",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("participant_id", sa.Integer(), sa.ForeignKey("participants.id"),
                  nullable=False),
        sa.Column("interval_start", sa.DateTime(), nullable=False),
        sa.Column("import_kwh", sa.Float(), nullable=False),
        sa.Column("export_kwh", sa.Float(), nullable=False),
        sa.Column("interval_minutes", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("source", sa.String(length=20), nullable=False),
        sa.Column("report_id", sa.Integer(), sa.ForeignKey("oadr_reports.id"), nullable=True),
        sa.Column("posted_by", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("superseded_at", sa.DateTime(), nullable=True),
        sa.UniqueConstraint("participant_id", "interval_start", "version",
                            name="uq_meter_reading_version"),
    )
    op.create_index("ix_meter_readings_lookup", "meter_readings",
                    ["feeder_id", "participant_id", "interval_start"])
    bind = op.get_bind()
    rows = bind.execute(sa.text(
        "SELECT u.feeder_id, u.participant_id, u.interval_start, u.energy_kwh, u.report_id, "
        "u.created_at, c.client_id FROM usage_measurements u LEFT JOIN clients c ON "
        "c.participant_id = u.participant_id ORDER BY u.participant_id, u.interval_start, "
        "u.id")).fetchall()
    readings = sa.table(
        "meter_readings", *(sa.column(n) for n in (
            "feeder_id", "participant_id", "interval_start", "import_kwh", "export_kwh",
            "interval_minutes", "version", "source", "report_id", "posted_by", "created_at",
            "superseded_at")))
    out: list[dict] = []
    for feeder, pid, t, kwh, report, created, client in rows:
        earlier = out[-1] if out and (out[-1]["participant_id"], out[-1]["interval_start"]) \
            == (pid, t) else None
        if earlier is not None:
            earlier["superseded_at"] = created
        out.append({"feeder_id": feeder, "participant_id": pid, "interval_start": t,
                    "import_kwh": kwh, "export_kwh": 0.0, "interval_minutes": 5,
                    "version": earlier["version"] + 1 if earlier else 1,
                    "source": "usage_report", "report_id": report,
                    "posted_by": client or f"participant-{pid}", "created_at": created,
                    "superseded_at": None})
    if out:
        op.bulk_insert(readings, out)
    op.drop_index("ix_usage_lookup", table_name="usage_measurements")
    op.drop_table("usage_measurements")


def downgrade() -> None:
    others = op.get_bind().execute(sa.text(
        "SELECT COUNT(*) FROM meter_readings WHERE source <> 'usage_report'")).scalar()
    if others:  # revision 0006 keeps only the USAGE reports' values
        raise RuntimeError(f"{others} meter readings posted through the API: revision 0006 "
                           "cannot hold them (delete them first)")
    op.create_table(
        "usage_measurements",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("feeder_id", sa.String(length=100), nullable=False),
        sa.Column("participant_id", sa.Integer(), sa.ForeignKey("participants.id"),
                  nullable=False),
        sa.Column("interval_start", sa.DateTime(), nullable=False),
        sa.Column("energy_kwh", sa.Float(), nullable=False),
        sa.Column("report_id", sa.Integer(), sa.ForeignKey("oadr_reports.id"), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_usage_lookup", "usage_measurements", ["participant_id",
                                                              "interval_start"])
    op.execute("INSERT INTO usage_measurements (feeder_id, participant_id, interval_start, "
               "energy_kwh, report_id, created_at) SELECT feeder_id, participant_id, "
               "interval_start, import_kwh, report_id, created_at FROM meter_readings "
               "ORDER BY id")
    op.drop_index("ix_meter_readings_lookup", table_name="meter_readings")
    op.drop_table("meter_readings")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("baseline")
