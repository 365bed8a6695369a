"""step bids: a bid is quadratic (a, b, c, p_flex_mw) or price-quantity steps (segments);
the quadratic columns become nullable for the step bids

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

QUADRATIC = ("a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw")


def upgrade() -> None:
    with op.batch_alter_table("bids") as batch:  # SQLite: the table is copied anew
        for name in QUADRATIC:
            batch.alter_column(name, existing_type=sa.Float(), nullable=True)
        batch.add_column(sa.Column("segments", sa.JSON(), nullable=True))


def downgrade() -> None:
    steps = op.get_bind().execute(sa.text(
        "SELECT COUNT(*) FROM bids WHERE segments IS NOT NULL")).scalar()
    if steps:  # their quadratic columns are empty: nothing to keep them as
        raise RuntimeError(f"{steps} step bids: revision 0004 cannot hold them (withdraw or "
                           "delete them first)")
    with op.batch_alter_table("bids") as batch:
        batch.drop_column("segments")
        for name in QUADRATIC:
            batch.alter_column(name, existing_type=sa.Float(), nullable=False)
