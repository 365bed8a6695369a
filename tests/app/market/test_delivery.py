"""Settlement on metered delivery of one binding interval (``app.market.settlement.
delivery_line``) against amounts worked out by hand. 5/60 h = 1/12 h; the penalty settings
are the defaults (factor 0.5, band 10 % of |cleared|, at least 0.01 MW).

A 5-minute reading of E kWh is E / 1000 x 12 MW over the interval."""

from __future__ import annotations

from decimal import Decimal

from app.market.settlement import PenaltySettings, delivery_line, metered_mw

S = PenaltySettings(factor=0.5, band_fraction=0.1, band_floor_mw=0.01)


def test_a_reading_as_mw():
    assert metered_mw("flexible_load", 25.0, 5.0) == Decimal("0.24")  # 20 kWh net import
    assert metered_mw("generator", 1.0, 21.0) == Decimal("0.24")  # net export
    assert metered_mw("storage", 10.0, 0.0) == Decimal("-0.12")  # charging: negative export


def test_a_flexible_load_that_delivers_what_it_was_cleared():
    """Cleared 0.1 MW at 60 $/MWh, baseline 0.34 MW, a reading of 20 kWh imported (0.24 MW):
    delivered 0.1 MW; rt = 60 x 0.1 / 12 = 0.5 $; no penalty; total 0.5 $."""
    line = delivery_line("flexible_load", 60.0, 0.1, 0.34, (20.0, 0.0), S)
    assert (line.cleared_mw, line.baseline_mw, line.metered_mw, line.delivered_mw) == (
        Decimal("0.1"), Decimal("0.34"), Decimal("0.24"), Decimal("0.10"))
    assert (line.rt_usd, line.penalty_usd, line.total_usd) == (
        Decimal("0.5"), Decimal(0), Decimal("0.5"))


def test_a_flexible_load_that_under_delivers_pays_a_penalty_beyond_its_band():
    """Cleared 0.2 MW at 80 $/MWh, baseline 0.5, meter 30 kWh = 0.36 MW: delivered 0.14 MW;
    band max(0.02, 0.01) = 0.02; outside |0.14 - 0.2| - 0.02 = 0.04 MW;
    penalty 0.5 x 80 x 0.04 / 12 = 0.133333333333 $; rt 80 x 0.14 / 12 = 0.933333333333 $;
    total 0.8 $."""
    line = delivery_line("flexible_load", 80.0, 0.2, 0.5, (30.0, 0.0), S)
    assert line.delivered_mw == Decimal("0.14")
    assert line.rt_usd == Decimal("0.933333333333")
    assert line.penalty_usd == Decimal("0.133333333333")
    assert line.total_usd == Decimal("0.800000000000")


def test_within_the_band_no_penalty_and_the_floor_band():
    """Cleared 0.2, delivered 0.19: |0.01| < band 0.02, no penalty. Cleared 0.05 (band
    max(0.005, 0.01) = 0.01), delivered 0.035: outside 0.005 MW, penalty 0.5 x 100 x 0.005 /
    12 = 0.020833333333 $."""
    assert delivery_line("flexible_load", 80.0, 0.2, 0.55, (30.0, 0.0), S
                         ).penalty_usd == 0  # baseline 0.55 - 0.36 = 0.19
    line = delivery_line("flexible_load", 100.0, 0.05, 0.395, (30.0, 0.0), S)
    assert line.delivered_mw == Decimal("0.035")
    assert line.penalty_usd == Decimal("0.020833333333")


def test_no_reading_is_no_delivery_and_a_penalty_on_all_of_it():
    """Cleared 0.2 MW at 60 $/MWh with no reading: delivered 0, rt 0; outside 0.2 - 0.02 =
    0.18 MW: penalty 0.5 x 60 x 0.18 / 12 = 0.45 $, total -0.45 $."""
    line = delivery_line("flexible_load", 60.0, 0.2, 0.5, None, S)
    assert (line.metered_mw, line.delivered_mw, line.rt_usd) == (None, 0, 0)
    assert line.penalty_usd == Decimal("0.45") and line.total_usd == Decimal("-0.45")


def test_a_flexible_load_not_dispatched_delivers_nothing_and_owes_nothing():
    line = delivery_line("flexible_load", 60.0, 0.0, 0.5, (30.0, 0.0), S)
    assert (line.delivered_mw, line.rt_usd, line.penalty_usd, line.total_usd) == (0, 0, 0, 0)


def test_a_dispatched_flexible_load_without_a_baseline_delivers_nothing():
    line = delivery_line("flexible_load", 60.0, 0.1, None, (30.0, 0.0), S)
    assert line.baseline_mw is None and line.delivered_mw == 0
    assert line.penalty_usd == Decimal("0.225")  # 0.5 x 60 x (0.1 - 0.01) / 12


def test_a_generator_and_a_battery_deliver_what_their_meters_export():
    """A generator cleared 0.25 MW exporting 20 kWh (0.24 MW) at 70 $/MWh: rt 70 x 0.24 /
    12 = 1.4 $, within its band (0.025). A battery cleared to charge 0.25 MW (-0.25) reads
    an import of 20.75 kWh = 0.249 MW: delivered -0.249 MW, rt 30 x -0.249 / 12 = -0.6225 $
    (it pays), no penalty; the baseline is not theirs."""
    g = delivery_line("generator", 70.0, 0.25, 0.9, (0.0, 20.0), S)
    assert (g.baseline_mw, g.delivered_mw, g.rt_usd, g.penalty_usd) == (
        None, Decimal("0.24"), Decimal("1.4"), 0)
    b = delivery_line("storage", 30.0, -0.25, None, (20.75, 0.0), S)
    assert b.delivered_mw == Decimal("-0.249")
    assert b.rt_usd == Decimal("-0.6225") and b.penalty_usd == 0
    assert b.total_usd == Decimal("-0.6225")


def test_a_negative_price_penalises_by_its_size():
    """At -40 $/MWh a generator cleared 0.2 MW that exports 0 (a missing export is a
    reading of 0): outside 0.2 - 0.02 = 0.18; penalty 0.5 x 40 x 0.18 / 12 = 0.3 $; rt 0."""
    line = delivery_line("generator", -40.0, 0.2, None, (0.0, 0.0), S)
    assert line.penalty_usd == Decimal("0.3") and line.total_usd == Decimal("-0.3")
