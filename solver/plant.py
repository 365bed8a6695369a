"""The plant: the real feeder the EMPC controls, for closed-loop simulation.

The realized demand and solar differ from the forecasts by a seeded relative error. Each
MPC step the plant applies the first interval of the plan (generator set-points, |V| at the
generator buses, cleared virtual generation, the bus energy-state schedule, the batteries'
charge and discharge), solves an AC
power flow (Newton) at the realized injections, and returns what a SCADA system would
measure. The slack (the substation) takes up the forecast error. With zero error the power
flow reproduces the optimizer's first interval.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from solver.formulation import (
    bus_fixed_injections_pu,
    generator_c1,
    generator_cost_usd_per_h,
)
from solver.inputs import EmpcInputs, Profiles
from solver.network import Network, branch_flows
from solver.powerflow import solve_power_flow
from solver.results import EmpcResult


@dataclass(frozen=True)
class PlantSettings:
    forecast_error: float = 0.0  # relative standard deviation of realized load and solar
    seed: int = 0


@dataclass(frozen=True)
class Measurement:
    """The feeder in one interval, at the realized demand and solar (MW, Mvar, p.u., deg)."""

    converged: bool
    max_mismatch_pu: float
    load_p_mw: np.ndarray  # (n_load,) realized stochastic demand
    load_q_mvar: np.ndarray
    solar_p_mw: np.ndarray  # (n_solar,)
    pg_mw: np.ndarray  # (n_gen,) applied; the slack's from the power flow
    qg_mvar: np.ndarray  # (n_gen,) from the power flow
    pvg_mw: np.ndarray  # (n_dc,) virtual generation applied
    vm_pu: np.ndarray  # (n_bus,)
    va_deg: np.ndarray
    x_pu_h: np.ndarray  # (n_bus,) bus energy state at the end of the interval
    pf_mw: np.ndarray  # (n_branch,)
    qf_mvar: np.ndarray
    pt_mw: np.ndarray
    qt_mvar: np.ndarray
    losses_mw: float
    demand_mw: float  # realized stochastic demand (before virtual generation)
    cost_usd_per_h: float  # the interval's cost rate at the applied dispatch
    # How far the realized operating point is outside the limits the plan respected (0 when
    # within): bus voltage (p.u.), generator Q (Mvar), branch apparent power (MVA).
    voltage_violation_pu: float = 0.0
    q_violation_mvar: float = 0.0
    flow_violation_mva: float = 0.0
    # (n_storage,) the batteries' states of charge at the end of the interval (MWh): their
    # charge and discharge applied as planned
    storage_soc_mwh: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def loss_pct(self) -> float:
        return 100.0 * self.losses_mw / max(self.demand_mw, 1e-9)


class Plant:
    """Realized profiles (forecast x (1 + error)) and the power flow of each interval."""

    def __init__(self, net: Network, forecast: Profiles, settings: PlantSettings) -> None:
        self.net, self.forecast, self.settings = net, forecast, settings
        rng = np.random.default_rng(settings.seed)
        e = settings.forecast_error
        shape_l, shape_s = forecast.load_p_mw.shape, forecast.solar_p_mw.shape
        err_l = 1.0 + e * rng.standard_normal(shape_l)
        err_s = 1.0 + e * rng.standard_normal(shape_s)
        self.load_p_mw = forecast.load_p_mw * err_l  # the same error keeps each power factor
        self.load_q_mvar = forecast.load_q_mvar * err_l
        self.solar_p_mw = np.clip(forecast.solar_p_mw * err_s, 0.0, None)

    def measure(self, k: int, plan: EmpcResult, inp: EmpcInputs) -> Measurement:
        """Apply interval 0 of ``plan`` (solved for ``inp``) during profile interval ``k``."""
        net = self.net
        n, base, g, d = net.n_bus, net.base_mva, net.gens, net.demand
        kk = k % self.forecast.n
        load_p, load_q = self.load_p_mw[kk], self.load_q_mvar[kk]
        solar = self.solar_p_mw[kk]
        pvg = plan.pvg_mw[0]
        x1 = plan.x_pu_h[1]
        charge_mw = (x1 - inp.x0_pu_h) / inp.dt_h * base  # the energy-state schedule
        # Solar minus the realized demand, as the formulation's fixed injections (MW, Mvar).
        realized = replace(inp, load_p_mw=load_p[None], load_q_mvar=load_q[None],
                           solar_p_mw=solar[None], price_usd_per_mwh=inp.price_usd_per_mwh[:1])
        p_fix, q_fix = (x[0] * base for x in bus_fixed_injections_pu(net, realized))
        np.add.at(p_fix, d.bus, pvg)
        np.add.at(q_fix, d.bus, d.tan_phi * pvg)
        p_fix -= charge_mw
        st, soc = net.storage, np.zeros(0)
        if st is not None and plan.storage_charge_mw.size:  # batteries: as planned
            np.add.at(p_fix, st.bus, plan.storage_discharge_mw[0] - plan.storage_charge_mw[0])
            np.add.at(q_fix, st.bus, plan.storage_q_mvar[0])
            soc = plan.storage_soc_mwh[1]
        p_gen, q_gen = np.zeros(n), np.zeros(n)
        np.add.at(p_gen, g.bus, plan.pg_mw[0])
        np.add.at(q_gen, g.bus, plan.qg_mvar[0])
        # Voltage-controlled: the buses of generators that run (a participant generator off,
        # P = Q = 0 without an offer, holds no voltage).
        off = np.zeros(g.n, bool)
        off[g.bidding] = (np.abs(plan.pg_mw[0][g.bidding]) + np.abs(plan.qg_mvar[0][g.bidding])
                          ) < 1e-9
        pv = np.setdiff1d(np.unique(g.bus[~off]), net.refs)
        vm_set = plan.vm_pu[0].copy()
        pf = solve_power_flow(net, p_fix + p_gen, q_fix + q_gen, vm_set, pv, plan.va_deg[0])
        # Generators: set-points as planned; the slack's P and every generator bus's Q are
        # what the power flow needs, shared out in proportion to the plan (equally if 0).
        pg, qg = plan.pg_mw[0].copy(), plan.qg_mvar[0].copy()
        for bus in np.unique(g.bus[~off]):
            at = np.flatnonzero((g.bus == bus) & ~off)
            q_need = pf.q_inj_mvar[bus] - q_fix[bus]
            qg[at] = _share(q_need, plan.qg_mvar[0][at])
            if bus in net.refs:
                pg[at] = _share(pf.p_inj_mw[bus] - p_fix[bus], plan.pg_mw[0][at])
        pf_mw, qf, pt_mw, qt = branch_flows(net, pf.vm_pu, pf.va_deg)
        b, br = net.buses, net.branches
        v_viol = np.maximum(b.vmin_pu - pf.vm_pu, pf.vm_pu - b.vmax_pu)
        q_viol = np.maximum(g.qmin_mvar - qg, qg - g.qmax_mvar)
        s_end = np.maximum(np.hypot(pf_mw, qf), np.hypot(pt_mw, qt))
        f_viol = np.where(br.rate_a_mva > 0, s_end - br.rate_a_mva, 0.0)
        c1 = generator_c1(net, inp)[0]
        cost = generator_cost_usd_per_h(net, c1, pg, qg)
        cost += float(np.sum(inp.bid_a[0] * pvg**2 + inp.bid_b[0] * pvg + inp.bid_c[0]))
        return Measurement(
            converged=pf.converged,
            max_mismatch_pu=pf.max_mismatch_pu,
            load_p_mw=load_p,
            load_q_mvar=load_q,
            solar_p_mw=solar,
            pg_mw=pg,
            qg_mvar=qg,
            pvg_mw=pvg,
            vm_pu=pf.vm_pu,
            va_deg=pf.va_deg,
            x_pu_h=x1,
            pf_mw=pf_mw,
            qf_mvar=qf,
            pt_mw=pt_mw,
            qt_mvar=qt,
            losses_mw=float(np.sum(pf_mw + pt_mw)),
            demand_mw=float(np.sum(load_p)),
            cost_usd_per_h=cost,
            voltage_violation_pu=float(max(v_viol.max(initial=0.0), 0.0)),
            q_violation_mvar=float(max(q_viol.max(initial=0.0), 0.0)),
            flow_violation_mva=float(max(f_viol.max(initial=0.0), 0.0)),
            storage_soc_mwh=soc,
        )


def _share(total: float, plan: np.ndarray) -> np.ndarray:
    """Split ``total`` over generators in proportion to their planned values."""
    s = float(np.sum(plan))
    if plan.size == 1 or abs(s) < 1e-12:
        return np.full(plan.size, total / plan.size)
    return plan * (total / s)
