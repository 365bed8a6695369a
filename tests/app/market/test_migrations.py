"""Migrations 0006 (generators and batteries) and 0007 (meter readings) on a database with a
market in it: an existing settlement keeps its amounts and sold what its virtual generation
was; the downgrade to 0005 refuses while a generator or a battery is registered (0005 has
nowhere to keep them) and works once there is none; USAGE values become versioned meter
readings and come back on the downgrade."""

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


def test_0007_turns_usage_reports_into_versioned_meter_readings(tmp_path):
    """Two USAGE values of one interval (a VEN's report and its correction) become versions
    1 and 2 of its meter reading, the first superseded when the second came; the downgrade
    gives them back."""
    url = f"sqlite:///{tmp_path / 'm.db'}"
    upgrade(url, "0006")
    engine = create_engine(url)
    with engine.begin() as c:
        c.execute(text("INSERT INTO participants (id, feeder_id, name, bus, kind, enabled, "
                       "created_at) VALUES (1, 'lebanon13', 'a', 2, 'flexible_load', 1, "
                       "'2026-07-15 14:00:00')"))
        c.execute(text("INSERT INTO clients (id, client_id, secret_hash, scope, enabled, "
                       "participant_id, created_at, secret_rotated_at) VALUES (1, "
                       "'participant-1-x', 'h', 'participant', 1, 1, '2026-07-15 14:00:00', "
                       "'2026-07-15 14:00:00')"))
        for rid, kwh, at in ((1, 41.5, "2026-07-15 15:06:00"),
                             (2, 40.0, "2026-07-15 15:20:00")):
            c.execute(text("INSERT INTO oadr_reports (id, feeder_id, participant_id, event_id, "
                           "body, created_at, modified_at) VALUES (:id, 'lebanon13', 1, 'e', "
                           "'{}', :at, :at)"), {"id": rid, "at": at})
            c.execute(text("INSERT INTO usage_measurements (feeder_id, participant_id, "
                           "interval_start, energy_kwh, report_id, created_at) VALUES "
                           "('lebanon13', 1, '2026-07-15 15:00:00.000000', :kwh, :rid, :at)"),
                      {"kwh": kwh, "rid": rid, "at": at})
    upgrade(url, "head")
    with engine.begin() as c:
        rows = c.execute(text("SELECT version, import_kwh, export_kwh, source, report_id, "
                              "posted_by, superseded_at FROM meter_readings ORDER BY id")).all()
    assert [tuple(r) for r in rows] == [
        (1, 41.5, 0.0, "usage_report", 1, "participant-1-x", "2026-07-15 15:20:00"),
        (2, 40.0, 0.0, "usage_report", 2, "participant-1-x", None)]
    command.downgrade(alembic_config(url), "0006")
    with engine.begin() as c:
        back = c.execute(text("SELECT energy_kwh, report_id FROM usage_measurements "
                              "ORDER BY id")).all()
    assert [tuple(r) for r in back] == [(41.5, 1), (40.0, 2)]
    engine.dispose()
