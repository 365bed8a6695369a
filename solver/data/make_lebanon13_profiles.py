"""Make one day of 5-minute profiles for the lebanon13 feeder (Lebanon, NH).

Output: one CSV row per 5-minute interval of the local day (America/New_York,
DST-aware; 288 rows on a normal day). Each timestamp is the interval START;
every value stands for the interval and is evaluated at its midpoint (+2.5 min).

- Demand: BDEW standard load profiles from demandlib (``bdew.ElecSlp``), mixed
  per load, PCHIP-interpolated 15 min -> 5 min, 1 % AR(1) noise, scaled so the
  7-load total peaks at exactly 6.0 MW; Q at each load's constant peak Q/P.
- Solar: pvlib Ineichen clear sky (Linke turbidity from pvlib's shipped file),
  Hay-Davies transposition to 30 deg south, SAPM cell temperature, PVWatts
  DC (14.08 % losses) and inverter (DC/AC 1.2, clips at 0.3 MW), times a
  seeded clear-sky index: a two-state (clear/cloudy) Markov chain, reaching
  PV2 one interval after PV1, Beta-distributed index when cloudy.
- Price: SYNTHETIC ISO-NE-like summer-weekday real-time LMP (no package ships
  ISO-NE prices): hourly anchor shape + AR(1) noise + two short spikes, >= 0.
- Bids of DC1..DC7 (virtual generation = demand given up): A*P^2 + B*P + C.

All randomness comes from one seed, so two runs give byte-identical files.
Provenance of every number: solver/data/lebanon13/README.md.
"""
from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import demandlib
import numpy as np
import pandas as pd
import pvlib
import scipy
from demandlib import bdew
from pvlib import inverter, irradiance, pvsystem, temperature
from scipy.interpolate import PchipInterpolator
from scipy.stats import beta, norm

TZ = "America/New_York"
SITE = dict(latitude=43.64, longitude=-72.25, tz=TZ, altitude=180.0)
FEEDER_PEAK_MW = 6.0
# id: (bus, peak P MW, peak Q Mvar) from feeder.json `peak_loads`
LOADS = {"L1": (2, 0.692441, 0.50202), "L2": (3, 0.692441, 0.444893),
         "L3": (6, 2.345643, 1.343335), "L4": (9, 0.294287, 0.138488),
         "L5": (10, 0.221581, 0.148875), "L6": (11, 0.294287, 0.261396),
         "L7": (12, 1.459319, 0.799769)}
# share of each load's (day-peak-normalised) BDEW shape; g* = commercial
MIX = {"L1": {"h0": 0.5, "g0": 0.5}, "L2": {"h0": 0.8, "g0": 0.2},
       "L3": {"h0": 0.3, "g0": 0.55, "g1": 0.15}, "L4": {"h0": 0.9, "g4": 0.1},
       "L5": {"h0": 1.0}, "L6": {"h0": 0.5, "g4": 0.5},
       "L7": {"h0": 0.4, "g0": 0.6}}
PV_BUS = {"PV1": 4, "PV2": 6}
PV_AC_MW, DC_AC_RATIO, TILT, AZIMUTH, ALBEDO = 0.3, 1.2, 30.0, 180.0, 0.2
GAMMA_PDC, ETA_INV = -0.0037, 0.96
# two-state cloud chain per 5 min: P(clear->cloudy), P(cloudy->clear); k corr
P_TO_CLOUDY, P_TO_CLEAR, RHO_PV = 0.06, 0.15, 0.8
K_BETA, K_LO, K_HI, PHI_K = (3.0, 2.0), 0.15, 0.95, 0.7
# hourly anchors 00..24 h (24 = next midnight), PCHIP in between
PRICE_ANCHORS = [32, 29, 27, 26, 26, 28, 35, 44, 48, 50, 55, 60, 66, 72, 80,
                 90, 105, 125, 132, 115, 88, 66, 50, 40, 32]  # $/MWh
RES_B_ANCHORS = [40, 38, 36, 36, 38, 60, 130, 150, 145, 110, 80, 72, 68, 65,
                 62, 60, 70, 105, 118, 112, 90, 70, 55, 45, 40]  # $/MWh
COM_B_ANCHORS = [35, 35, 35, 35, 35, 35, 45, 90, 140, 155, 155, 155, 150, 150,
                 150, 150, 150, 130, 85, 60, 50, 45, 40, 38, 35]  # $/MWh
A_RANGE, B_SCALE_RANGE = (20.0, 80.0), (0.9, 1.1)


def day_index(date: str) -> pd.DatetimeIndex:
    """5-minute interval starts from local midnight to the next local midnight."""
    start = pd.Timestamp(date).tz_localize(TZ)
    end = (pd.Timestamp(date) + pd.Timedelta(days=1)).tz_localize(TZ)
    return pd.date_range(start, end, freq="5min", inclusive="left")


def wall_hours(idx: pd.DatetimeIndex, offset_min: float = 2.5) -> np.ndarray:
    """Local wall-clock hour of day (0..24) of each interval midpoint."""
    return np.asarray(idx.hour + (idx.minute + offset_min) / 60.0, dtype=float)


def hourly_curve(anchors: list[float], hours: np.ndarray) -> np.ndarray:
    """Shape-preserving (PCHIP) curve through hourly anchors at 0..24 h."""
    return PchipInterpolator(np.arange(25.0), np.asarray(anchors, float))(hours)


def bdew_day(date: str, kinds: list[str]) -> pd.DataFrame:
    """BDEW 15-min values of the date, padded by one value either side."""
    ts = pd.Timestamp(date)
    with warnings.catch_warnings():  # ElecSlp sets simplefilter("error") globally
        slp = bdew.ElecSlp(year=ts.year).get_profiles(*kinds)
    lo, hi = ts - pd.Timedelta("15min"), ts + pd.Timedelta("1D")
    day = slp.loc[lo:hi]
    if day.index[0] > lo:      # 1 January: repeat the first value
        day = pd.concat([day.iloc[:1], day])
    if day.index[-1] < hi:     # 31 December: repeat the last value
        day = pd.concat([day, day.iloc[-1:]])
    return day.reset_index(drop=True)


def load_shapes(day15: pd.DataFrame, hours: np.ndarray) -> dict[str, np.ndarray]:
    """Per-load mixed shape: 15-min averages at their midpoints -> PCHIP."""
    t15 = np.arange(len(day15)) * 0.25 - 0.125  # midpoints; first = 23:45 of day-1
    base = {k: PchipInterpolator(t15, day15[k].to_numpy())(hours) for k in day15}
    base = {k: v / v.max() for k, v in base.items()}
    return {lid: sum(w * base[k] for k, w in mix.items()) for lid, mix in MIX.items()}


def ar1(n: int, phi: float, sd: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) series with lag-1 coefficient phi and std sd."""
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0]
    for t in range(1, n):
        x[t] = phi * x[t - 1] + np.sqrt(1 - phi**2) * e[t]
    return sd * x


def loads_pq(shapes: dict[str, np.ndarray], rng: np.random.Generator) -> pd.DataFrame:
    """P, Q per load; noisy shapes scaled so the feeder total peaks at 6.0 MW."""
    raw = {lid: LOADS[lid][1] * s * (1 + ar1(len(s), 0.95, 0.01, rng))
           for lid, s in shapes.items()}
    scale = FEEDER_PEAK_MW / np.max(sum(raw.values()))
    p = pd.DataFrame({lid: np.round(scale * r, 6) for lid, r in raw.items()})
    k = int(p.sum(axis=1).idxmax())  # remove the rounding residue at the peak
    p.loc[k, "L3"] = round(p.loc[k, "L3"] + FEEDER_PEAK_MW - p.loc[k].sum(), 6)
    out = {}
    for lid, (_, pk, qk) in LOADS.items():
        out[f"load_{lid}_p_mw"] = p[lid].to_numpy()
        out[f"load_{lid}_q_mvar"] = np.round(p[lid].to_numpy() * qk / pk, 6)
    return pd.DataFrame(out)


def clear_sky_index(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) clear-sky index of PV1, PV2: one two-state Markov chain of the
    cloud field, reaching PV2 one interval after PV1; cloudy k = Beta drawn
    through AR(1) Gaussians correlated rho_pv between the plants."""
    u = rng.uniform(size=n + 1)
    s = np.zeros(n + 1, dtype=bool)
    s[0] = u[0] < P_TO_CLOUDY / (P_TO_CLOUDY + P_TO_CLEAR)  # stationary start
    for t in range(1, n + 1):
        s[t] = s[t - 1] ^ (u[t] < (P_TO_CLEAR if s[t - 1] else P_TO_CLOUDY))
    z = rng.standard_normal((n, 2))  # correlated pair, no LAPACK involved
    e = np.column_stack([z[:, 0], RHO_PV * z[:, 0] + np.sqrt(1 - RHO_PV**2) * z[:, 1]])
    w = np.empty((n, 2))
    w[0] = e[0]
    for t in range(1, n):
        w[t] = PHI_K * w[t - 1] + np.sqrt(1 - PHI_K**2) * e[t]
    k_cloudy = K_LO + (K_HI - K_LO) * beta.ppf(norm.cdf(w), *K_BETA)
    return np.where(np.column_stack([s[1:], s[:-1]]), k_cloudy, 1.0)


def pv_ac(idx: pd.DatetimeIndex, kc: np.ndarray) -> tuple[pd.DataFrame, np.ndarray]:
    """AC output (MW) of both plants and the clear-sky POA (W/m2)."""
    mid, loc = idx + pd.Timedelta("150s"), pvlib.location.Location(**SITE)
    cs = loc.get_clearsky(mid, model="ineichen")  # Linke turbidity lookup
    sp = loc.get_solarposition(mid)
    poa = irradiance.get_total_irradiance(
        TILT, AZIMUTH, sp["apparent_zenith"], sp["azimuth"], cs["dni"],
        cs["ghi"], cs["dhi"], dni_extra=irradiance.get_extra_radiation(mid),
        albedo=ALBEDO, model="haydavies")["poa_global"].fillna(0.0).to_numpy()
    t_air = 20.5 + 7.0 * np.cos(2 * np.pi * (wall_hours(idx) - 15.0) / 24.0)  # degC
    pars = temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"]["open_rack_glass_polymer"]
    loss = 1 - pvsystem.pvwatts_losses() / 100.0
    up = (sp["apparent_elevation"].to_numpy() > 0)
    out = {}
    for j, pid in enumerate(PV_BUS):
        g = poa * kc[:, j]
        tc = temperature.sapm_cell(g, t_air, 1.0, **pars)
        pdc = pvsystem.pvwatts_dc(g, tc, DC_AC_RATIO * PV_AC_MW, GAMMA_PDC) * loss
        pac = inverter.pvwatts(np.asarray(pdc), PV_AC_MW / ETA_INV, ETA_INV)
        out[f"pv_{pid}_p_mw"] = np.round(np.clip(pac, 0, PV_AC_MW) * up, 6) + 0.0
    return pd.DataFrame(out), poa


def price(hours: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Synthetic RT LMP ($/MWh): anchor shape x (1 + AR(1) 6 %) + 2 spikes."""
    p = hourly_curve(PRICE_ANCHORS, hours) * (1 + ar1(len(hours), 0.9, 0.06, rng))
    for _ in range(2):
        start = rng.uniform(14.0, 20.0)
        dur = rng.integers(2, 5) / 12.0  # 10-20 min
        p += rng.uniform(60.0, 180.0) * ((hours >= start) & (hours < start + dur))
    return np.round(np.maximum(p, 0.0), 6)


def bids(hours: np.ndarray, rng: np.random.Generator) -> pd.DataFrame:
    """A ($/MW^2h), B ($/MWh), C ($/h) per participant DCi at load Li."""
    res, com = hourly_curve(RES_B_ANCHORS, hours), hourly_curve(COM_B_ANCHORS, hours)
    out = {}
    for i, lid in enumerate(LOADS, start=1):
        w_com = sum(v for k, v in MIX[lid].items() if k.startswith("g"))
        a, m = rng.uniform(*A_RANGE), rng.uniform(*B_SCALE_RANGE)
        out[f"bid_DC{i}_a_usd_per_mw2h"] = np.full(len(hours), round(a, 6))
        out[f"bid_DC{i}_b_usd_per_mwh"] = np.round(m * (w_com * com + (1 - w_com) * res), 6)
        out[f"bid_DC{i}_c_usd_per_h"] = np.zeros(len(hours))
    return pd.DataFrame(out)


def build(date: str, seed: int) -> tuple[pd.DataFrame, dict[str, float]]:
    """Assemble the day's table and a few diagnostics."""
    idx = day_index(date)
    hours = wall_hours(idx)
    r_load, r_pv, r_price, r_bid = (np.random.default_rng(s)
                                    for s in np.random.SeedSequence(seed).spawn(4))
    shapes = load_shapes(bdew_day(date, ["h0", "g0", "g1", "g4"]), hours)
    kc = clear_sky_index(len(idx), r_pv)
    pv, poa = pv_ac(idx, kc)
    df = pd.concat([pd.DataFrame({"timestamp": [t.isoformat() for t in idx],
                                  "price_usd_per_mwh": price(hours, r_price)}),
                    loads_pq(shapes, r_load), pv, bids(hours, r_bid)], axis=1)
    day = kc[poa > 0]  # sun-up intervals
    info = {"k_corr": float(np.corrcoef(day.T)[0, 1]),
            "cloudy_frac": float(np.mean(day < 1.0))}
    return df, info


def check(df: pd.DataFrame, n_expected: int) -> None:
    """Sanity checks required of the file."""
    total, pv = df.filter(regex=r"^load_L\d_p_mw$").sum(axis=1), df.filter(like="pv_")
    assert len(df) == n_expected and not df.isna().any().any()
    assert round(total.max(), 6) == FEEDER_PEAK_MW
    assert (pv.to_numpy() >= 0).all() and (pv.to_numpy() <= PV_AC_MW).all()
    assert (pv.iloc[:36] == 0).all().all() and (pv.iloc[-36:] == 0).all().all()
    assert (df["price_usd_per_mwh"] >= 0).all()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--date", default="2026-07-15")
    ap.add_argument("--seed", type=int, default=20260715)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(__file__).resolve().parent / "lebanon13" / f"profiles_{args.date}.csv"
    df, info = build(args.date, args.seed)
    check(df, len(day_index(args.date)))
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(out, index=False, float_format="%.6f", lineterminator="\n")
    total, pr = df.filter(regex=r"^load_L\d_p_mw$").sum(axis=1), df["price_usd_per_mwh"]
    vers = {m.__name__: m.__version__ for m in (demandlib, pvlib, pd, np, scipy)}
    print(f"wrote {out} ({len(df)} rows); versions {vers}")
    print(f"total load: max {total.max():.6f} MW at {df.timestamp[total.idxmax()]}, "
          f"min {total.min():.3f} MW, energy {total.sum() / 12:.2f} MWh")
    for c in df.filter(like="pv_"):
        print(f"{c}: max {df[c].max():.3f} MW, energy {df[c].sum() / 12:.3f} MWh")
    print(f"clear-sky index (sun up): cloudy {info['cloudy_frac']:.0%} of intervals, "
          f"PV1/PV2 corr {info['k_corr']:.2f}")
    print(f"price: min {pr.min():.1f}, mean {pr.mean():.1f}, max {pr.max():.1f} $/MWh "
          f"(max at {df.timestamp[pr.idxmax()]})")
    clear = pr.to_numpy()[:, None] > df.filter(like="_b_usd").to_numpy()
    print("intervals with price > B per DC:", clear.sum(axis=0).tolist(), "of", len(df))


if __name__ == "__main__":
    main()
