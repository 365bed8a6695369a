"""generators and batteries as participants: their ratings on the participant, a
generator's derate and a battery's target on a bid, measured states of charge, their
dispatch (device_results), and a settlement's energy sold and bought

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

RATINGS = ("p_min_mw", "p_max_mw", "q_min_mvar", "q_max_mvar", "ramp_mw_per_h", "s_max_mva",
           "energy_mwh", "soc_min_mwh", "soc_max_mwh", "charge_mw", "discharge_mw",
           "charge_efficiency", "discharge_efficiency", "soc_initial_mwh")


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        for name in RATINGS:
            batch.add_column(sa.Column(name, sa.Float(), nullable=True))
    with op.batch_alter_table("bids") as batch:
        batch.add_column(sa.Column("p_max_mw", sa.Float(), nullable=True))
        batch.add_column(sa.Column("soc_target_mwh", sa.Float(), nullable=True))
    with op.batch_alter_table("measurements") as batch:
        batch.add_column(sa.Column("storage_soc_mwh", sa.JSON(), nullable=True))
    with op.batch_alter_table("settlements") as batch:
        batch.add_column(sa.Column("p_out_mw", sa.Float(), nullable=False,
                                   server_default="0"))
        batch.add_column(sa.Column("p_in_mw", sa.Float(), nullable=False, server_default="0"))
    # Every settlement so far is a flexible load's: what it sold is its virtual generation.
    op.execute("UPDATE settlements SET p_out_mw = virtual_generation_mw")
    op.create_table(
        "device_results",
        sa.Column("run_id", sa.Integer(), sa.ForeignKey("runs.id"), primary_key=True),
        sa.Column("interval_start", sa.DateTime(), primary_key=True),
        sa.Column("participant_id", sa.Integer(), sa.ForeignKey("participants.id"),
                  primary_key=True),
        sa.Column("kind", sa.String(length=40), nullable=False),
        sa.Column("binding", sa.Boolean(), nullable=False),
        sa.Column("bus", sa.Integer(), nullable=False),
        sa.Column("p_mw", sa.Float(), nullable=False),
        sa.Column("q_mvar", sa.Float(), nullable=False),
        sa.Column("offered_mw", sa.Float(), nullable=True),
        sa.Column("charge_mw", sa.Float(), nullable=True),
        sa.Column("discharge_mw", sa.Float(), nullable=True),
        sa.Column("soc_mwh", sa.Float(), nullable=True),
        sa.Column("lmp_usd_per_mwh", sa.Float(), nullable=False),
    )
    op.create_index("ix_device_participant", "device_results",
                    ["participant_id", "interval_start"])


def downgrade() -> None:
    others = op.get_bind().execute(sa.text(
        "SELECT COUNT(*) FROM participants WHERE kind <> 'flexible_load'")).scalar()
    if others:  # revision 0005 has nowhere to keep their ratings or their results
        raise RuntimeError(f"{others} generator or storage participants: revision 0005 "
                           "cannot hold them (delete them first)")
    op.drop_index("ix_device_participant", table_name="device_results")
    op.drop_table("device_results")
    with op.batch_alter_table("settlements") as batch:
        batch.drop_column("p_in_mw")
        batch.drop_column("p_out_mw")
    with op.batch_alter_table("measurements") as batch:
        batch.drop_column("storage_soc_mwh")
    with op.batch_alter_table("bids") as batch:
        batch.drop_column("soc_target_mwh")
        batch.drop_column("p_max_mw")
    with op.batch_alter_table("participants") as batch:
        for name in reversed(RATINGS):
            batch.drop_column(name)
