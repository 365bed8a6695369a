"""Migration 0006 (generators and batteries) on a database with a market in it: an
existing settlement keeps its amounts and sold what its virtual generation was; the
downgrade to 0005 refuses while a generator or a battery is registered (0005 has nowhere to
keep them) and works once there is none."""

from __future__ import annotations

import pytest
from alembic import command
from sqlalchemy import create_engine, text

from app.db import alembic_config, upgrade


def test_0006_keeps_settlements_and_refuses_a_downgrade_that_would_lose_devices(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.db'}"
    upgrade(url, "0005")
    engine = create_engine(url)
    with engine.begin() as c:
        c.execute(text("INSERT INTO participants (id, feeder_id, name, bus, kind, enabled, "
                       "created_at) VALUES (1, 'lebanon13', 'a', 2, 'flexible_load', 1, "
                       "'2026-07-15 14:00:00')"))
        c.execute(text("INSERT INTO runs (id, feeder_id, interval_start, horizon, status, "
                       "method, late, created_at, solver_version, settings) VALUES (1, "
                       "'lebanon13', '2026-07-15 15:00:00', 5, 'succeeded', 'aladin', 0, "
                       "'2026-07-15 14:59:00', 'x', '{}')"))
        c.execute(text("INSERT INTO settlements (id, feeder_id, run_id, participant_id, "
                       "interval_start, bid_id, lmp_usd_per_mwh, virtual_generation_mw, "
                       "payment_usd, cost_usd, surplus_usd) VALUES (1, 'lebanon13', 1, 1, "
                       "'2026-07-15 15:00:00', NULL, 70.0, 0.065, '0.379166666667', "
                       "'0.2', '0.179166666667')"))
    upgrade(url, "head")
    with engine.begin() as c:
        row = c.execute(text("SELECT p_out_mw, p_in_mw, payment_usd FROM settlements")).one()
        assert tuple(row) == (0.065, 0.0, "0.379166666667")
        c.execute(text("INSERT INTO participants (id, feeder_id, name, bus, kind, enabled, "
                       "created_at, energy_mwh) VALUES (2, 'lebanon13', 'b', 9, 'storage', 1, "
                       "'2026-07-15 14:00:00', 0.5)"))
    with pytest.raises(RuntimeError, match="1 generator or storage participants"):
        command.downgrade(alembic_config(url), "0005")
    with engine.begin() as c:
        c.execute(text("DELETE FROM participants WHERE id = 2"))
    command.downgrade(alembic_config(url), "0005")
    with engine.begin() as c:
        cols = [r[1] for r in c.execute(text("PRAGMA table_info(settlements)"))]
        assert "p_out_mw" not in cols and "virtual_generation_mw" in cols
    engine.dispose()
