"""The EMPC ACOPF formulation (docs/formulation.md), as CasADi expressions.

``build_model(net, T, dt_h, owned)`` writes the problem for the buses in ``owned``: their
resources, their balance equations (the state equation for P, the Q balance), the limits of
the branch ends at them and copies of the voltage of every foreign bus they connect to. The
centralized problem owns every bus; an ALADIN area owns its own. One code path writes both,
so they cannot drift apart.

Decision variables, per interval k = 0..T-1 (all p.u. on base_mva, angles in rad):
``Vm, Va`` (local buses: owned, then copies), ``Pg, Qg`` (owned generators),
``Pvg`` (owned participants' virtual generation; ``Qvg = tan_phi * Pvg``), ``y`` (the
cost variables of the owned generators' piecewise-linear costs, $/h) and the bus energy
state ``x[k+1]`` of the owned buses; ``x[0] = x0`` is a parameter.

Constraints (paper eq. pbPm, pbQm, rlimits, flow limits):
  Pg + Pvg + Pgs - Pds - P(V) - (x[k+1] - x[k]) / dT = 0     (P state equation)
  Qg + Qvg       - Qds - Q(V)                      = 0        (Q balance)
  (Pg[k] - Pg[k-1]) / dT in [R_min, R_max]  (k = 0 against the last applied set-point)
  |S_end|^2 <= rate_a^2 at each owned branch end with a rating
  Va_f - Va_t in [angmin, angmax] where the case sets angle limits
  (y - slope_s X) / S >= intercept_s / S for each segment s of a piecewise-linear cost of
  X = Pg or Qg, with y = S u and u the variable (S = baseMVA x the cost's mean slope, so u
  moves like a dispatch in p.u.; see ``pwl_scales``)
  Va = the case's angle at every reference bus
Objective: sum_k sum_g c2 Pg^2 + c1[k] Pg + c0 (+ qc2 Qg^2 + qc1 Qg + qc0) + sum y
+ sum_dc A[k] Pvg^2 + B[k] Pvg + C[k] ($/h with P in MW), divided by ``cost_scale``.

The market's other resources, each only where the network has them (without them the model
is the paper's, variable for variable): bid steps (``ControllableDemand.segments`` = K: K
variables s_j in [0, MW_j] per participant after x in y, added to its Pvg in the balances,
priced c_j[k] s_j: parameters at the end of p); participant generators (``Generators.bid``:
generators whose P bounds, A and C come with each run's offer, ``EmpcInputs.gen_offers``,
their B as their c1; off without an offer) and inverter ratings (``Generators.s_max_mva``:
Pg^2 + Qg^2 <= S^2, a constraint family after the piecewise-linear rows); batteries
(``Network.storage``: P_ch, P_dis, Q and the state of charge after the steps in y, its
equation, P_ch P_dis <= ``STORAGE_EXCLUSIVE`` and the rating as constraint families of their
own, wear and the value of what is left in the objective; the state of charge's bounds, a
target's among them, widened to what the battery can reach from its measured state,
``soc_bounds_mwh``, so that none makes a solve infeasible); participant generators' step
offers (``Generators.bid_segments`` = K: K variables s_j in [0, MW_j] per owned participant
generator after the batteries in y, priced c_j[k] s_j, parameters at the end of p, and the
row Pg - sum_j s_j, a constraint family after the batteries', = 0 where the offer has steps
and free elsewhere, where every s_j is held at 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from solver.inputs import EmpcInputs, StorageInputs
from solver.network import Network, Storage, branch_admittances

INF = np.inf
# An area's copy of a neighbour's |V| is kept within the neighbour's limits widened by this
# (p.u.). Free copies let a small area "buy" power through impossible copy voltages: on
# case118 cut at random into [7, 111] buses, the 7-bus area's first local solve put a copy at
# 1.73 p.u. and ALADIN diverged (consensus 1.5 -> 306 in 7 iterations); bounded, 17 iterations.
COPY_VM_MARGIN_PU = 0.05
# A battery never charges and discharges at once: P_ch P_dis <= this (p.u.^2; both at most
# 1e-5 p.u. at once), the complementarity relaxed (Scholtes) so that IPOPT and ALADIN's
# coordinator can take it. Inactive wherever the prices are positive (doing both only loses
# energy then); it binds where a negative price pays for burning energy.
STORAGE_EXCLUSIVE = 1e-10


@dataclass(frozen=True)
class Layout:
    """Where each quantity sits in the decision vector y (index arrays)."""

    vm: np.ndarray  # (T, n_local)
    va: np.ndarray  # (T, n_local)
    pg: np.ndarray  # (T, n_gen_local)
    qg: np.ndarray  # (T, n_gen_local)
    pvg: np.ndarray  # (T, n_dc_local)
    cc: np.ndarray  # (T, n_pwl_local): piecewise-linear cost variables (u = y / S)
    x: np.ndarray  # (T, n_owned): x[k+1]
    n: int
    # (T, n_dc_local * K): the participants' bid steps, participant-major (after x, so a
    # model without steps is laid out as the paper's)
    seg: np.ndarray | None = None
    # (T, n_storage_local) each battery's P_ch, P_dis, Q (p.u.) and soc[k+1] (p.u.h), after
    # the steps (None: no battery)
    ch: np.ndarray | None = None
    dis: np.ndarray | None = None
    qst: np.ndarray | None = None
    soc: np.ndarray | None = None
    # (T, n_bid_local * K): the participant generators' offer steps (p.u.), generator-major,
    # after the batteries (None: ``Generators.bid_segments`` = 0)
    gseg: np.ndarray | None = None


@dataclass(frozen=True)
class ConstraintRows:
    """Where each constraint family sits in g."""

    p_balance: np.ndarray  # (T, n_owned)
    q_balance: np.ndarray  # (T, n_owned)
    ramp: np.ndarray  # (T, n_ramp_gens)
    flow: np.ndarray  # (T, n_limited_ends)
    angle: np.ndarray  # (T, n_angle_limited)
    pwl: np.ndarray  # (T, n_pwl_segments_local)
    n: int
    apparent: np.ndarray | None = None  # (T, n_rated_gens): P^2 + Q^2 of rated generators
    soc: np.ndarray | None = None  # (T, n_storage): the state-of-charge equations
    exclusive: np.ndarray | None = None  # (T, n_storage): P_ch P_dis <= STORAGE_EXCLUSIVE
    storage_apparent: np.ndarray | None = None  # (T, n_rated_storage)
    # (T, n_bid_local): Pg - sum_j s_j of each participant generator (with offer steps)
    gen_steps: np.ndarray | None = None


@dataclass(frozen=True)
class EmpcModel:
    """The symbolic EMPC problem for a set of owned buses (all, or one area's)."""

    net: Network
    T: int
    dt_h: float
    cost_scale: float
    owned: np.ndarray  # global bus indices owned, in order
    local_buses: np.ndarray  # owned then copies (global indices)
    gens: np.ndarray  # global generator indices owned
    dcs: np.ndarray  # global participant indices owned
    ramp_gens: np.ndarray  # positions in ``gens`` with a finite ramp limit
    layout: Layout
    rows: ConstraintRows
    y: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    n_p: int
    flow_rate_pu: np.ndarray  # (n_limited_ends,) rating of each limited end
    angle_limits_rad: np.ndarray  # (n_angle_limited, 2)
    # Each owned piecewise-linear segment s (row u[term] - slope X >= lb, scaled by S):
    pwl_seg_term: np.ndarray  # (n_seg,) position of its term in layout.cc
    pwl_seg_x: np.ndarray  # (T, n_seg) index in y of its X (Pg or Qg, p.u.)
    pwl_seg_slope: np.ndarray  # (n_seg,) slope / S, per MW (Mvar)
    pwl_seg_lb: np.ndarray  # (n_seg,) intercept / S
    bid_gens: np.ndarray  # positions in ``gens`` of the market's participant generators
    rated_gens: np.ndarray  # positions in ``gens`` with an inverter rating S
    sts: np.ndarray  # global battery indices owned
    rated_sts: np.ndarray  # positions in ``sts`` with an inverter rating S

    @property
    def copies(self) -> np.ndarray:
        return self.local_buses[self.owned.size :]

    # ------------------------------------------------------------------ numeric data

    def params(self, inp: EmpcInputs) -> np.ndarray:
        """The parameter vector p for these inputs (layout matches ``build_model``)."""
        pfix, qfix = bus_fixed_injections_pu(self.net, inp)
        c1 = generator_c1(self.net, inp)[:, self.gens]
        x0 = np.asarray(inp.x0_pu_h, float)[self.owned]
        pg_prev = np.nan_to_num(inp.pg_prev_mw[self.gens], nan=0.0) / self.net.base_mva
        parts = [
            pfix[:, self.owned].ravel(),
            qfix[:, self.owned].ravel(),
            c1.ravel(),
            inp.bid_a[:, self.dcs].ravel(),
            inp.bid_b[:, self.dcs].ravel(),
            inp.bid_c[:, self.dcs].ravel(),
            x0,
            pg_prev,
        ]
        if self.layout.seg is not None:
            parts.append(self._steps(inp, inp.seg_price_usd_per_mwh).ravel())
        if self.bid_gens.size:
            a, c = self._offer(inp, "a_usd_per_mw2h"), self._offer(inp, "c_usd_per_h")
            parts += [a.ravel(), c.ravel()]
        if self.sts.size:
            st = self._storage_inputs(inp)
            base = self.net.base_mva
            parts += [np.asarray(st.soc0_mwh, float)[self.sts] / base,
                      np.asarray(st.wear_usd_per_mwh, float)[:, self.sts].ravel(),
                      np.asarray(st.value_usd_per_mwh, float)[self.sts]]
        if self.layout.gseg is not None:
            parts.append(self._gen_steps(inp, "seg_price_usd_per_mwh").ravel())
        return np.concatenate(parts)

    def _storage_inputs(self, inp: EmpcInputs) -> StorageInputs:
        """The batteries' inputs (a battery without any: half full, no wear, worth 0)."""
        if inp.storage is not None:
            return inp.storage
        st = self.net.storage
        assert st is not None
        return StorageInputs(soc0_mwh=(st.soc_min_mwh + st.soc_max_mwh) / 2,
                             wear_usd_per_mwh=np.zeros((inp.T, st.n)),
                             value_usd_per_mwh=np.zeros(st.n),
                             soc_target_mwh=np.full(st.n, np.nan))

    def soc0_mwh(self, inp: EmpcInputs) -> np.ndarray | None:
        """Every battery's measured state of charge (None: the network has none)."""
        if self.net.storage is None:
            return None
        return np.asarray(self._storage_inputs(inp).soc0_mwh, float)

    def storage_pu(self, y: np.ndarray) -> tuple[np.ndarray, ...]:
        """(T, n_storage_local) P_ch, P_dis, Q (p.u.) and soc[1..T] (p.u.h) at ``y``."""
        lay = self.layout
        if lay.ch is None or lay.dis is None or lay.qst is None or lay.soc is None:
            empty = np.zeros((self.T, 0))
            return empty, empty, empty, empty
        return y[lay.ch], y[lay.dis], y[lay.qst], y[lay.soc]

    def _offer(self, inp: EmpcInputs, name: str) -> np.ndarray:
        """(T, n_bid_local) a field of the owned participant generators' offers, 0 where a
        generator does not offer (no offer: no cost and no output)."""
        o = inp.gen_offers
        if o is None:
            return np.zeros((inp.T, self.bid_gens.size))
        col = self.net.gens.bid[self.gens[self.bid_gens]]
        return np.where(self._offered(inp), np.asarray(getattr(o, name), float)[:, col], 0.0)

    def _offered(self, inp: EmpcInputs) -> np.ndarray:
        """(T, n_bid_local) whether each owned participant generator offers."""
        o = inp.gen_offers
        if o is None:
            return np.zeros((inp.T, self.bid_gens.size), bool)
        return np.asarray(o.on, bool)[:, self.net.gens.bid[self.gens[self.bid_gens]]]

    @property
    def gen_segments(self) -> int:
        """K, the steps a participant generator's offer may have (0: none)."""
        return self.net.gens.bid_segments

    def _gen_steps(self, inp: EmpcInputs, name: str) -> np.ndarray:
        """(T, n_bid_local, K) a field of the owned participant generators' offer steps
        (``seg_mw`` or ``seg_price_usd_per_mwh``), 0 where an offer is off or has none."""
        o, K = inp.gen_offers, self.gen_segments
        values = None if o is None else getattr(o, name)
        if values is None:
            return np.zeros((inp.T, self.bid_gens.size, K))
        values = np.asarray(values, float)
        if values.ndim != 3 or values.shape[0] != inp.T or values.shape[2] != K:
            raise ValueError(f"gen_offers.{name} has shape {values.shape}: want (T, n_bid, K) "
                             f"= ({inp.T}, n_bid, {K})")
        col = self.net.gens.bid[self.gens[self.bid_gens]]
        return np.where(self._offered(inp)[:, :, None], values[:, col, :], 0.0)

    def _stepped(self, inp: EmpcInputs) -> np.ndarray:
        """(T, n_bid_local) whether each owned participant generator's offer has steps (on,
        with a step of more than 0 MW): there its P is the sum of the steps taken."""
        return np.any(self._gen_steps(inp, "seg_mw") > 0, axis=2)

    @property
    def segments(self) -> int:
        """K, the bid steps a participant may have (0: none)."""
        return self.net.demand.segments

    def _steps(self, inp: EmpcInputs, values: np.ndarray | None) -> np.ndarray:
        """(T, n_dc_local, K) of the owned participants' steps (zeros without)."""
        K, T = self.segments, inp.T
        if values is None:
            return np.zeros((T, self.dcs.size, K))
        return np.asarray(values, float).reshape(T, self.net.demand.n, K)[:, self.dcs, :]

    def vg_pu(self, y: np.ndarray) -> np.ndarray:
        """(T, n_dc_local) each owned participant's virtual generation at ``y`` (p.u.): its
        quadratic part plus its steps."""
        lay = self.layout
        vg = np.asarray(y[lay.pvg], float)
        if lay.seg is not None:
            T, nd = lay.pvg.shape
            vg = vg + np.asarray(y[lay.seg], float).reshape(T, nd, self.segments).sum(axis=2)
        return vg

    def bounds(self, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds lbx, ubx (copies' |V| loosely: their owners bound them)."""
        net, lay, base = self.net, self.layout, self.net.base_mva
        lbx, ubx = np.full(lay.n, -INF), np.full(lay.n, INF)
        n_own = self.owned.size
        b = net.buses
        lbx[lay.vm[:, :n_own]] = b.vmin_pu[self.owned]
        ubx[lay.vm[:, :n_own]] = b.vmax_pu[self.owned]
        # Copies: their owners' |V| limits widened by COPY_VM_MARGIN_PU, so never binding at
        # consensus (where the owner's own limits hold), but no area can price power
        # through a copy voltage no bus can have.
        lbx[lay.vm[:, n_own:]] = np.maximum(b.vmin_pu[self.copies] - COPY_VM_MARGIN_PU, 0.0)
        ubx[lay.vm[:, n_own:]] = b.vmax_pu[self.copies] + COPY_VM_MARGIN_PU
        for ref, angle in zip(net.refs, np.deg2rad(net.ref_angles_deg()), strict=True):
            at = np.flatnonzero(self.owned == ref)
            if at.size:
                lbx[lay.va[:, at[0]]] = angle
                ubx[lay.va[:, at[0]]] = angle
        g = net.gens
        lbx[lay.pg] = g.pmin_mw[self.gens] / base
        ubx[lay.pg] = g.pmax_mw[self.gens] / base
        lbx[lay.qg] = g.qmin_mvar[self.gens] / base
        ubx[lay.qg] = g.qmax_mvar[self.gens] / base
        if self.bid_gens.size:  # a participant generator runs only where it offers
            at, on = self.bid_gens, self._offered(inp)
            lbx[lay.pg[:, at]] = self._offer(inp, "p_min_mw") / base
            ubx[lay.pg[:, at]] = self._offer(inp, "p_max_mw") / base
            lbx[lay.qg[:, at]] = np.where(on, g.qmin_mvar[self.gens[at]] / base, 0.0)
            ubx[lay.qg[:, at]] = np.where(on, g.qmax_mvar[self.gens[at]] / base, 0.0)
        lbx[lay.pvg] = 0.0
        ubx[lay.pvg] = vg_max_mw(net, inp)[:, self.dcs] / base
        lbx[lay.x] = b.energy_min_pu_h[self.owned]
        ubx[lay.x] = b.energy_max_pu_h[self.owned]
        if lay.seg is not None:
            lbx[lay.seg] = 0.0
            ubx[lay.seg] = np.maximum(self._steps(inp, inp.seg_mw), 0.0).reshape(
                inp.T, -1) / base
        if self.sts.size and lay.ch is not None and lay.dis is not None \
                and lay.qst is not None and lay.soc is not None:
            st, j = self.net.storage, self.sts
            assert st is not None
            si = self._storage_inputs(inp)
            on = available(si, self.T, st.n)[:, j]  # idle where its owner made no offer
            lbx[lay.ch], ubx[lay.ch] = 0.0, np.where(on, st.charge_mw[j] / base, 0.0)
            lbx[lay.dis], ubx[lay.dis] = 0.0, np.where(on, st.discharge_mw[j] / base, 0.0)
            q = np.where(np.isfinite(st.s_max_mva[j]), st.s_max_mva[j], 0.0) / base
            lbx[lay.qst], ubx[lay.qst] = np.where(on, -q, 0.0), np.where(on, q, 0.0)
            lo, hi = soc_bounds_mwh(st, si, self.T, self.dt_h)
            lbx[lay.soc], ubx[lay.soc] = lo[:, j] / base, hi[:, j] / base
        if lay.gseg is not None:  # a step offer's steps; none (0 MW) where it has none
            mw = self._gen_steps(inp, "seg_mw")
            lbx[lay.gseg] = 0.0
            ubx[lay.gseg] = np.where(mw > 0, mw, 0.0).reshape(inp.T, -1) / base
        return lbx, ubx

    def g_bounds(self, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
        rows, lbg, ubg = self.rows, np.zeros(self.rows.n), np.zeros(self.rows.n)
        g = self.net.gens
        rg = self.gens[self.ramp_gens]
        lbg[rows.ramp] = g.ramp_down_mw_per_h[rg] / self.net.base_mva
        ubg[rows.ramp] = g.ramp_up_mw_per_h[rg] / self.net.base_mva
        first = np.isnan(inp.pg_prev_mw[rg])  # no applied set-point yet: no k = 0 ramp
        lbg[rows.ramp[0, first]] = -INF
        ubg[rows.ramp[0, first]] = INF
        lbg[rows.flow] = -INF
        ubg[rows.flow] = self.flow_rate_pu**2
        lbg[rows.angle] = self.angle_limits_rad[:, 0]
        ubg[rows.angle] = self.angle_limits_rad[:, 1]
        lbg[rows.pwl] = self.pwl_seg_lb
        ubg[rows.pwl] = INF
        if rows.apparent is not None and self.rated_gens.size:
            s_max = g.s_max_mva[self.gens[self.rated_gens]] / self.net.base_mva
            lbg[rows.apparent] = -INF
            ubg[rows.apparent] = s_max**2
        if rows.exclusive is not None:
            lbg[rows.exclusive] = -INF
            ubg[rows.exclusive] = STORAGE_EXCLUSIVE
        if rows.storage_apparent is not None and self.net.storage is not None:
            s_max = self.net.storage.s_max_mva[self.sts[self.rated_sts]] / self.net.base_mva
            lbg[rows.storage_apparent] = -INF
            ubg[rows.storage_apparent] = s_max**2
        if rows.gen_steps is not None:  # P = the steps taken where an offer has steps
            free = ~self._stepped(inp)
            lbg[rows.gen_steps[free]] = -INF
            ubg[rows.gen_steps[free]] = INF
        return lbg, ubg

    def flat_start(self, inp: EmpcInputs) -> np.ndarray:
        """A starting point: the case's voltages where it has them (a MATPOWER case's VM and
        VA, as MATPOWER's ``opf.start = 2``), else |V| = 1 and the reference angle, clipped
        to the limits; dispatch mid-range (as MATPOWER: 1 p.u. inside a one-sided limit, 0
        with none), each cost variable on its highest segment there."""
        lbx, ubx = self.bounds(inp)
        lay = self.layout
        y0 = np.zeros(lay.n)
        b = self.net.buses
        if b.vm_pu is not None and b.va_deg is not None:  # the case's own voltages
            y0[lay.vm] = b.vm_pu[self.local_buses]
            y0[lay.va] = np.deg2rad(b.va_deg[self.local_buses])
        else:
            y0[lay.vm] = 1.0
            y0[lay.va] = np.deg2rad(self.net.ref_angles_deg()[0])
        lo, hi = np.where(np.isfinite(lbx), lbx, -1e3), np.where(np.isfinite(ubx), ubx, 1e3)
        y0 = np.clip(y0, lo, hi)
        for idx in (lay.pg, lay.qg):
            a, b = lbx[idx], ubx[idx]
            with np.errstate(invalid="ignore"):
                y0[idx] = np.where(
                    np.isfinite(a) & np.isfinite(b), (a + b) / 2,
                    np.where(np.isfinite(a), a + 1, np.where(np.isfinite(b), b - 1, 0.0)),
                )
        y0[lay.x] = np.clip(0.0, lo[lay.x], hi[lay.x])
        if lay.gseg is not None:  # steps half taken: P's mid-range for a step offer
            y0[lay.gseg] = (lbx[lay.gseg] + ubx[lay.gseg]) / 2
        if self.pwl_seg_term.size:
            lines = self.pwl_seg_slope * y0[self.pwl_seg_x] * self.net.base_mva + self.pwl_seg_lb
            top = np.full(lay.cc.shape, -INF)
            np.maximum.at(top.T, self.pwl_seg_term, lines.T)
            y0[lay.cc] = top
        return y0

    def shift(self, y: np.ndarray) -> np.ndarray:
        """Shift a solution one interval earlier (last interval repeated): the MPC warm start."""
        lay = self.layout
        groups = (lay.vm, lay.va, lay.pg, lay.qg, lay.pvg, lay.cc, lay.x, lay.seg, lay.ch,
                  lay.dis, lay.qst, lay.soc, lay.gseg)
        return _shifted(y, tuple(g for g in groups if g is not None))

    def shift_rows(self, v: np.ndarray) -> np.ndarray:
        """The same shift of a vector over the constraint rows g (their multipliers)."""
        r = self.rows
        groups = (r.p_balance, r.q_balance, r.ramp, r.flow, r.angle, r.pwl, r.apparent, r.soc,
                  r.exclusive, r.storage_apparent, r.gen_steps)
        return _shifted(v, tuple(g for g in groups if g is not None))


def _shifted(v: np.ndarray, groups: tuple[np.ndarray, ...]) -> np.ndarray:
    """v with each (T, ...) index group moved one interval earlier (the last one kept)."""
    out = v.copy()
    for idx in groups:
        if idx.size and idx.shape[0] > 1:
            out[idx[:-1]] = v[idx[1:]]
    return out


def available(si: StorageInputs, T: int, n: int) -> np.ndarray:
    """(T, n) whether each battery takes part in each interval (``StorageInputs.available``;
    None: always)."""
    if si.available is None:
        return np.ones((T, n), bool)
    on = np.asarray(si.available, bool)
    if on.shape != (T, n):
        raise ValueError(f"available has shape {on.shape}: want ({T}, {n})")
    return on


def soc_bounds_mwh(st: Storage, si: StorageInputs, T: int, dt_h: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) the least and the most state of charge (MWh) each battery may have at the end
    of each interval k (soc[k+1]): [soc_min, soc_max], the lower bound raised to a target
    where it has one (``StorageInputs.soc_target_mwh``: (n,) at the horizon's end, or
    (T, n) per interval; NaN none; clipped to [soc_min, soc_max]).

    Neither can make the problem infeasible: the lower bound is at most soc0 + (k+1) dT
    eta_c P_ch_max, the most the battery reaches from its measured soc0 charging at its
    rating, and the upper at least soc0 - (k+1) dT P_dis_max / eta_d, the least it reaches
    discharging at its rating (the ratings: P_ch and P_dis's limits, at most its inverter's
    S; only the intervals it is ``available`` in count). Charging at the rating until at
    min(soc_max, the bound) (or discharging until at soc_max from above it) then meets every
    bound, so a soc0 outside [soc_min, soc_max] or a
    target out of reach is met as soon as it can be, never a failed solve."""
    soc0 = np.asarray(si.soc0_mwh, float)
    target = np.asarray(si.soc_target_mwh, float)
    if target.shape == (st.n,):  # the horizon's end
        target = np.r_[np.full((T - 1, st.n), np.nan), target[None, :]]
    if target.shape != (T, st.n):
        raise ValueError(f"soc_target_mwh has shape {target.shape}: want ({st.n},) or "
                         f"({T}, {st.n})")
    lower = np.where(np.isfinite(target), np.clip(target, st.soc_min_mwh, st.soc_max_mwh),
                     st.soc_min_mwh)
    # hours from soc0 to the end of interval k in which it may charge or discharge
    after = dt_h * np.cumsum(available(si, T, st.n), axis=0)
    most = soc0 + after * st.charge_efficiency * np.minimum(st.charge_mw, st.s_max_mva)
    least = soc0 - after * np.minimum(st.discharge_mw, st.s_max_mva) / st.discharge_efficiency
    return np.minimum(lower, most), np.maximum(st.soc_max_mwh, least)


def pwl_scales(net: Network) -> np.ndarray:
    """S of each piecewise-linear cost term ($/h per unit of its variable): baseMVA x the mean
    |slope| of its segments (at least 1 $/MWh), so the variable is of the size of a p.u.
    dispatch and ALADIN's proximal term weighs it like one."""
    pwl = net.gens.pwl
    if pwl is None:
        return np.zeros(0)
    mean = np.bincount(pwl.term, np.abs(pwl.slope), pwl.n) / np.bincount(pwl.term, None, pwl.n)
    return net.base_mva * np.maximum(mean, 1.0)


def bus_fixed_injections_pu(net: Network, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) fixed P and Q injections per bus in p.u.: solar minus stochastic demand."""
    T, n, base = inp.T, net.n_bus, net.base_mva
    pfix, qfix = np.zeros((T, n)), np.zeros((T, n))
    np.add.at(pfix.T, net.loads.bus, -inp.load_p_mw.T)
    np.add.at(qfix.T, net.loads.bus, -inp.load_q_mvar.T)
    np.add.at(pfix.T, net.solar.bus, inp.solar_p_mw.T)
    return pfix / base, qfix / base


def generator_c1(net: Network, inp: EmpcInputs) -> np.ndarray:
    """(T, n_gen) linear cost: the wholesale price for price-following generators."""
    c1 = np.tile(net.gens.c1, (inp.T, 1))
    pf = net.gens.price_following
    c1[:, pf] = inp.price_usd_per_mwh[:, None]
    bid, o = net.gens.bidding, inp.gen_offers
    if bid.size and o is not None:  # a participant generator's B where it offers, else 0
        col = net.gens.bid[bid]
        c1[:, bid] = np.where(np.asarray(o.on, bool)[:, col],
                              np.asarray(o.b_usd_per_mwh, float)[:, col], 0.0)
    return c1


def generator_cost_usd_per_h(
    net: Network, c1: np.ndarray, pg_mw: np.ndarray, qg_mvar: np.ndarray
) -> float:
    """The generators' cost rate ($/h) at one interval's dispatch: polynomial P costs with
    the linear coefficients ``c1``, reactive power costs and piecewise-linear costs (the
    largest of each cost's lines, as its cost variable is at the optimum)."""
    g = net.gens
    cost = float(np.sum(g.c2 * pg_mw**2 + c1 * pg_mw + g.c0))
    if g.qc2 is not None:
        cost += float(np.sum(g.qc2 * qg_mvar**2 + g.qc1 * qg_mvar + g.qc0))
    if g.pwl is not None:
        pwl = g.pwl
        x = np.where(pwl.reactive[pwl.term], qg_mvar[pwl.gen[pwl.term]],
                     pg_mw[pwl.gen[pwl.term]])
        lines = pwl.slope * x + pwl.intercept
        best = np.full(pwl.n, -np.inf)
        np.maximum.at(best, pwl.term, lines)
        cost += float(np.sum(best))
    return cost


def vg_max_mw(net: Network, inp: EmpcInputs) -> np.ndarray:
    """(T, n_dc) P_VG_max: the offered MW where the inputs carry them, else a fraction of
    the participant's load forecast (paper: 20%)."""
    if inp.vg_max_mw is not None:
        return np.maximum(np.asarray(inp.vg_max_mw, float).reshape(inp.T, net.demand.n), 0.0)
    d = net.demand
    return np.maximum(inp.load_p_mw[:, d.load], 0.0) * d.vg_max_fraction


def _pick(v: ca.SX, idx: np.ndarray) -> ca.SX:
    """Elements idx of a column, as a column (an empty one for no indices). CasADi indexes
    a 1 x 1 column with a list into a row: reshaped back."""
    return ca.reshape(v[idx.tolist()], -1, 1) if idx.size else ca.SX(0, 1)


def _col(a: np.ndarray) -> ca.DM:
    return ca.DM(np.asarray(a, dtype=float).reshape(-1, 1))


def _sparse_dm(m: sp.spmatrix) -> ca.DM:
    m = sp.csc_matrix(m)
    sparsity = ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())
    return ca.DM(sparsity, m.data.tolist())


def build_model(
    net: Network,
    T: int,
    dt_h: float,
    owned: np.ndarray | None = None,
    cost_scale: float = 1.0,
) -> EmpcModel:
    """Build the EMPC problem for ``owned`` buses (default: all, the centralized problem):
    what they hold, the decision vector and parameter layouts, the constraint families in
    the order of g (P state equations, Q balances, ramps, flow limits, angle limits,
    piecewise-linear cost rows, then the optional families: inverter ratings, the batteries'
    rows, the participant generators' step rows) and the objective."""
    scope = _scope(net, owned)
    layout = _layout(T, scope)
    y = ca.SX.sym("y", layout.n)
    par = _parameters(T, scope)
    ends = _branch_ends(net, scope)
    angles = _angle_limited(net, scope)
    pwl = _pwl_segments(net, scope, layout)
    powers = [_end_powers(y, layout, ends, k) for k in range(T)]
    p_bal, q_bal = _balances(y, layout, par, _injections(net, scope), ends, powers, dt_h)
    ramp = _ramps(y, layout, par, scope.ramp_gens, dt_h)
    flow = _flows(powers, ends.limited)
    angle = _angle_differences(y, layout, angles)
    pwl_rows = _pwl_rows(y, layout, pwl, net.base_mva)
    cost = _objective(y, layout, par, _costs(net, scope.gens), pwl, net.base_mva,
                      scope.bid_gens, dt_h)
    families = [p_bal, q_bal, ramp, flow, angle, pwl_rows]
    sizes = [scope.owned.size, scope.owned.size, scope.ramp_gens.size, ends.limited.size,
             angles.from_loc.size, pwl.term.size]
    named: dict[str, int] = {}  # the optional families' positions in ``families``
    if scope.rated_gens.size:  # only then: a model without ratings is the paper's
        named["apparent"] = len(families)
        families.append(_apparent(y, layout, scope.rated_gens))
        sizes.append(scope.rated_gens.size)
    if scope.sts.size and net.storage is not None:
        soc_rows, exclusive, rated = _storage_rows(y, layout, par, net.storage, scope, dt_h)
        for name, fam, size in (("soc", soc_rows, scope.sts.size),
                                ("exclusive", exclusive, scope.sts.size),
                                ("storage_apparent", rated, scope.rated_sts.size)):
            if size:
                named[name] = len(families)
                families.append(fam)
                sizes.append(size)
    if scope.gen_steps and scope.bid_gens.size:  # only then: without steps, as before
        named["gen_steps"] = len(families)
        families.append(_gen_step_rows(y, layout, scope.bid_gens))
        sizes.append(scope.bid_gens.size)
    g, rows = _stacked(families, sizes, T, named)
    return EmpcModel(
        net=net,
        T=T,
        dt_h=dt_h,
        cost_scale=cost_scale,
        owned=scope.owned,
        local_buses=scope.local,
        gens=scope.gens,
        dcs=scope.dcs,
        ramp_gens=scope.ramp_gens,
        layout=layout,
        rows=rows,
        y=y,
        p=par.p,
        f=cost / cost_scale,
        g=g,
        n_p=par.n,
        flow_rate_pu=ends.rate[ends.limited],
        angle_limits_rad=angles.limits_rad,
        pwl_seg_term=pwl.term,
        pwl_seg_x=pwl.x,
        pwl_seg_slope=pwl.slope,
        pwl_seg_lb=pwl.lb,
        bid_gens=scope.bid_gens,
        rated_gens=scope.rated_gens,
        sts=scope.sts,
        rated_sts=scope.rated_sts,
    )


@dataclass(frozen=True)
class _Scope:
    """What a model for a set of owned buses holds (global indices, in order)."""

    owned: np.ndarray  # the owned buses
    is_owned: np.ndarray  # (n_bus,) bool
    touch: np.ndarray  # the branches with an end at an owned bus
    local: np.ndarray  # the local buses: owned, then copies of the foreign buses they reach
    loc: np.ndarray  # (n_bus,) position of each bus in ``local``, -1 for none
    gens: np.ndarray  # the owned generators
    dcs: np.ndarray  # the owned participants (controllable demand)
    ramp_gens: np.ndarray  # positions in ``gens`` with a finite ramp limit
    pwl_terms: np.ndarray  # the owned generators' piecewise-linear cost terms
    pwl_segments: np.ndarray  # the segments of those terms
    bid_steps: int  # K, the steps of each participant's bid (0: none)
    bid_gens: np.ndarray  # positions in ``gens`` of participant generators
    rated_gens: np.ndarray  # positions in ``gens`` with an inverter rating
    sts: np.ndarray  # the owned batteries
    rated_sts: np.ndarray  # positions in ``sts`` with an inverter rating
    gen_steps: int  # K, the steps of each participant generator's offer (0: none)


def _scope(net: Network, owned: np.ndarray | None) -> _Scope:
    """The local buses, resources and cost terms of ``owned`` buses (None: every bus)."""
    n = net.n_bus
    owned = np.arange(n) if owned is None else np.asarray(owned, dtype=int)
    is_owned = np.zeros(n, bool)
    is_owned[owned] = True
    br = net.branches
    touch = np.flatnonzero(is_owned[br.f] | is_owned[br.t])
    far = np.r_[br.t[touch][is_owned[br.f[touch]]], br.f[touch][is_owned[br.t[touch]]]]
    copies = np.unique(far[~is_owned[far]])
    local = np.r_[owned, copies].astype(int)
    loc = -np.ones(n, dtype=int)
    loc[local] = np.arange(local.size)
    gens = np.flatnonzero(is_owned[net.gens.bus])
    sts = (np.flatnonzero(is_owned[net.storage.bus]) if net.storage is not None
           else np.zeros(0, int))
    finite_ramp = np.isfinite(net.gens.ramp_up_mw_per_h[gens]) | np.isfinite(
        net.gens.ramp_down_mw_per_h[gens]
    )
    pwl = net.gens.pwl
    if pwl is not None and pwl.n:
        pwl_terms = np.flatnonzero(is_owned[net.gens.bus[pwl.gen]])
        pwl_segments = np.flatnonzero(np.isin(pwl.term, pwl_terms))
    else:
        pwl_terms = pwl_segments = np.zeros(0, dtype=int)
    return _Scope(
        owned=owned,
        is_owned=is_owned,
        touch=touch,
        local=local,
        loc=loc,
        gens=gens,
        dcs=np.flatnonzero(is_owned[net.demand.bus]),
        ramp_gens=np.flatnonzero(finite_ramp),
        pwl_terms=pwl_terms,
        pwl_segments=pwl_segments,
        bid_steps=int(net.demand.segments),
        bid_gens=(np.flatnonzero(net.gens.bid[gens] >= 0) if net.gens.bid is not None
                  else np.zeros(0, int)),
        rated_gens=(np.flatnonzero(np.isfinite(net.gens.s_max_mva[gens]))
                    if net.gens.s_max_mva is not None else np.zeros(0, int)),
        sts=sts,
        rated_sts=(np.flatnonzero(np.isfinite(net.storage.s_max_mva[sts]))
                   if net.storage is not None else np.zeros(0, int)),
        gen_steps=int(net.gens.bid_segments) if net.gens.bid is not None else 0,
    )


def _layout(T: int, scope: _Scope) -> Layout:
    """The decision vector's layout: per interval [Vm, Va, Pg, Qg, Pvg, cost variables],
    then x[1..T], then (with bid steps) each interval's steps, then (with batteries) each
    interval's [P_ch, P_dis, Q] and soc[1..T], then (with offer steps) each interval's
    participant generators' steps."""
    n_loc, n_own = scope.local.size, scope.owned.size
    ng, nd, nc = scope.gens.size, scope.dcs.size, scope.pwl_terms.size
    per_k = 2 * n_loc + 2 * ng + nd + nc
    base_k = np.arange(T)[:, None] * per_k
    ns = scope.sts.size
    st0 = T * per_k + T * n_own + T * nd * scope.bid_steps  # the batteries' block
    gs0, n_gs = st0 + 4 * T * ns, scope.bid_gens.size * scope.gen_steps  # the offer steps'
    return Layout(
        vm=base_k + np.arange(n_loc),
        va=base_k + n_loc + np.arange(n_loc),
        pg=base_k + 2 * n_loc + np.arange(ng),
        qg=base_k + 2 * n_loc + ng + np.arange(ng),
        pvg=base_k + 2 * n_loc + 2 * ng + np.arange(nd),
        cc=base_k + 2 * n_loc + 2 * ng + nd + np.arange(nc),
        x=T * per_k + np.arange(T)[:, None] * n_own + np.arange(n_own),
        n=gs0 + T * n_gs,
        seg=(T * per_k + T * n_own + np.arange(T)[:, None] * nd * scope.bid_steps
             + np.arange(nd * scope.bid_steps)) if scope.bid_steps else None,
        ch=st0 + np.arange(T)[:, None] * 3 * ns + np.arange(ns) if ns else None,
        dis=st0 + np.arange(T)[:, None] * 3 * ns + ns + np.arange(ns) if ns else None,
        qst=st0 + np.arange(T)[:, None] * 3 * ns + 2 * ns + np.arange(ns) if ns else None,
        soc=st0 + 3 * T * ns + np.arange(T)[:, None] * ns + np.arange(ns) if ns else None,
        gseg=(gs0 + np.arange(T)[:, None] * n_gs + np.arange(n_gs)) if scope.gen_steps
        else None,
    )


@dataclass(frozen=True)
class _Params:
    """The parameter vector p and its blocks (the order of ``EmpcModel.params``)."""

    p: ca.SX
    n: int
    pfix: ca.SX  # (T, n_own) fixed P injection, p.u.
    qfix: ca.SX  # (T, n_own) fixed Q injection, p.u.
    c1: ca.SX  # (T, ng) linear cost coefficients
    bid_a: ca.SX  # (T, nd) participants' bids
    bid_b: ca.SX
    bid_c: ca.SX
    x0: ca.SX  # (n_own,) the energy state at k = 0
    pg_prev: ca.SX  # (ng,) the last applied set-points, p.u.
    step_price: ca.SX | None  # (T, nd * K) the bid steps' prices, $/MWh (None: no steps)
    offer_a: ca.SX | None  # (T, n_bid) participant generators' A, $/MW^2h (None: none)
    offer_c: ca.SX | None  # (T, n_bid) their C, $/h (0 where they do not offer)
    soc0: ca.SX | None  # (ns,) the batteries' measured state of charge, p.u.h (None: none)
    wear: ca.SX | None  # (T, ns) $/MWh discharged
    soc_value: ca.SX | None  # (ns,) $/MWh left at the horizon's end
    gen_step_price: ca.SX | None  # (T, n_bid * K) offer steps' prices, $/MWh (None: none)


def _parameters(T: int, scope: _Scope) -> _Params:
    """p: Pfix, Qfix (T x n_own), c1 (T x ng), bids A, B, C (T x nd), x0, pg_prev, with bid
    steps their prices (T x nd K), with participant generators their offers' A and C (T x
    n_bid each; their B is their c1), with batteries soc0, wear (T x ns) and the value of
    what is left, with offer steps their prices (T x n_bid K)."""
    n_own, ng, nd = scope.owned.size, scope.gens.size, scope.dcs.size
    n_steps, nb, ns = nd * scope.bid_steps, scope.bid_gens.size, scope.sts.size
    n_gsteps = nb * scope.gen_steps
    n_p = (2 * T * n_own + T * ng + 3 * T * nd + n_own + ng + T * n_steps + 2 * T * nb
           + ns + T * ns + ns + T * n_gsteps)
    p = ca.SX.sym("p", n_p)
    offs = np.cumsum([0, T * n_own, T * n_own, T * ng, T * nd, T * nd, T * nd, n_own, ng,
                      T * n_steps, T * nb, T * nb, ns, T * ns, ns, T * n_gsteps])

    def block(i: int, cols: int) -> ca.SX:
        """Block i as a (T, cols) matrix (stored row by row)."""
        return ca.reshape(p[int(offs[i]) : int(offs[i + 1])], cols, T).T

    return _Params(
        p=p,
        n=n_p,
        pfix=block(0, n_own),
        qfix=block(1, n_own),
        c1=block(2, ng),
        bid_a=block(3, nd),
        bid_b=block(4, nd),
        bid_c=block(5, nd),
        x0=p[int(offs[6]) : int(offs[7])],
        pg_prev=p[int(offs[7]) : int(offs[8])],
        step_price=block(8, n_steps) if n_steps else None,
        offer_a=block(9, nb) if nb else None,
        offer_c=block(10, nb) if nb else None,
        soc0=p[int(offs[11]) : int(offs[12])] if ns else None,
        wear=block(12, ns) if ns else None,
        soc_value=p[int(offs[13]) : int(offs[14])] if ns else None,
        gen_step_price=block(14, n_gsteps) if n_gsteps else None,
    )


@dataclass(frozen=True)
class _Ends:
    """The branch ends at owned buses (end at bus a, far end at bus b): from ends, then to
    ends. S_a = Vm_a^2 conj(Yaa) + Vm_a Vm_b conj(Yab) e^{j(th_a - th_b)}."""

    ia: np.ndarray  # local position of bus a
    ib: np.ndarray  # local position of bus b
    ys_re: ca.DM  # Yaa
    ys_im: ca.DM
    ym_re: ca.DM  # Yab
    ym_im: ca.DM
    inc: ca.DM  # (n_own, n_ends) incidence: owned bus <- end
    rate: np.ndarray  # (n_ends,) rating, p.u. (0: none)
    limited: np.ndarray  # the ends with a rating


def _branch_ends(net: Network, scope: _Scope) -> _Ends:
    """The admittances, buses and ratings of the branch ends at owned buses."""
    br, touch, is_owned = net.branches, scope.touch, scope.is_owned
    yff, yft, ytf, ytt = branch_admittances(br)
    ends_from = touch[is_owned[br.f[touch]]]
    ends_to = touch[is_owned[br.t[touch]]]
    end_br = np.r_[ends_from, ends_to]
    end_side = np.r_[np.zeros(ends_from.size, int), np.ones(ends_to.size, int)]
    y_self = np.where(end_side == 0, yff[end_br], ytt[end_br])
    y_mut = np.where(end_side == 0, yft[end_br], ytf[end_br])
    a_bus = np.where(end_side == 0, br.f[end_br], br.t[end_br])
    b_bus = np.where(end_side == 0, br.t[end_br], br.f[end_br])
    own_pos = _owned_positions(net, scope)
    inc = sp.csr_matrix(
        (np.ones(end_br.size), (own_pos[a_bus], np.arange(end_br.size))),
        shape=(scope.owned.size, end_br.size),
    )
    rate = br.rate_a_mva[end_br] / net.base_mva
    return _Ends(
        ia=scope.loc[a_bus],
        ib=scope.loc[b_bus],
        ys_re=_col(y_self.real),
        ys_im=_col(y_self.imag),
        ym_re=_col(y_mut.real),
        ym_im=_col(y_mut.imag),
        inc=_sparse_dm(inc),
        rate=rate,
        limited=np.flatnonzero(rate > 0),
    )


def _owned_positions(net: Network, scope: _Scope) -> np.ndarray:
    """(n_bus,) position of each bus in ``scope.owned``, -1 for a bus not owned."""
    own_pos = -np.ones(net.n_bus, dtype=int)
    own_pos[scope.owned] = np.arange(scope.owned.size)
    return own_pos


@dataclass(frozen=True)
class _Angles:
    """The branches with an angle-difference limit that the model imposes (those whose from
    bus it owns)."""

    from_loc: np.ndarray  # local position of the from bus
    to_loc: np.ndarray  # local position of the to bus
    limits_rad: np.ndarray  # (n, 2) [angmin, angmax]


def _angle_limited(net: Network, scope: _Scope) -> _Angles:
    """The angle-limited branches from owned buses (the area owning the from bus imposes
    the limit)."""
    br = net.branches
    ang_br = scope.touch[scope.is_owned[br.f[scope.touch]]]
    ang_br = ang_br[(br.angmin_deg[ang_br] > -360) | (br.angmax_deg[ang_br] < 360)]
    return _Angles(
        from_loc=scope.loc[br.f[ang_br]],
        to_loc=scope.loc[br.t[ang_br]],
        limits_rad=np.deg2rad(np.c_[br.angmin_deg[ang_br], br.angmax_deg[ang_br]]),
    )


@dataclass(frozen=True)
class _Injections:
    """Where the owned resources inject and the owned buses' shunts."""

    gen_inc: ca.DM  # (n_own, ng) owned bus <- generator
    dc_inc: ca.DM  # (n_own, nd) owned bus <- participant
    tan_phi: ca.DM  # (nd, 1) Qvg / Pvg of each participant
    st_inc: ca.DM | None  # (n_own, ns) owned bus <- battery (None: none)
    gsh: ca.DM  # (n_own, 1) shunt conductance, p.u.
    bsh: ca.DM  # (n_own, 1) shunt susceptance, p.u.


def _injections(net: Network, scope: _Scope) -> _Injections:
    """The incidence of the owned generators and participants and the owned buses' shunts."""
    n_own, ng, nd, ns = scope.owned.size, scope.gens.size, scope.dcs.size, scope.sts.size
    own_pos = _owned_positions(net, scope)
    gen_bus = own_pos[net.gens.bus[scope.gens]]
    dc_bus = own_pos[net.demand.bus[scope.dcs]]
    return _Injections(
        gen_inc=_sparse_dm(sp.csr_matrix((np.ones(ng), (gen_bus, np.arange(ng))), (n_own, ng))),
        dc_inc=_sparse_dm(sp.csr_matrix((np.ones(nd), (dc_bus, np.arange(nd))), (n_own, nd))),
        tan_phi=_col(net.demand.tan_phi[scope.dcs]),
        st_inc=None if not ns or net.storage is None else _sparse_dm(sp.csr_matrix(
            (np.ones(ns), (own_pos[net.storage.bus[scope.sts]], np.arange(ns))), (n_own, ns))),
        gsh=_col(net.buses.gs_mw[scope.owned] / net.base_mva),
        bsh=_col(net.buses.bs_mvar[scope.owned] / net.base_mva),
    )


@dataclass(frozen=True)
class _Costs:
    """The owned generators' polynomial cost coefficients (c1 is a parameter)."""

    c2: ca.DM
    c0: ca.DM
    q: tuple[ca.DM, ca.DM, ca.DM] | None  # qc2, qc1, qc0; None without (non-zero) Q costs


def _costs(net: Network, gens: np.ndarray) -> _Costs:
    """The polynomial P and Q cost coefficients of generators ``gens``."""
    g = net.gens
    q_cost = g.qc2 is not None and bool(
        np.any(g.qc2[gens] != 0) or np.any(g.qc1[gens] != 0) or np.any(g.qc0[gens] != 0)
    )
    return _Costs(
        c2=_col(g.c2[gens]),
        c0=_col(g.c0[gens]),
        q=(_col(g.qc2[gens]), _col(g.qc1[gens]), _col(g.qc0[gens])) if q_cost else None,
    )


@dataclass(frozen=True)
class _PwlSegments:
    """The segments of the owned piecewise-linear cost terms: segment j is the row
    u[term_j] - slope_j X_j >= lb_j, X_j its generator's Pg or Qg (MW, Mvar), both sides
    divided by the term's scale S (``pwl_scales``)."""

    term: np.ndarray  # (n_seg,) position of its term in layout.cc
    x: np.ndarray  # (T, n_seg) index in y of its X (p.u.)
    slope: np.ndarray  # (n_seg,) slope / S
    lb: np.ndarray  # (n_seg,) intercept / S
    slope_col: ca.DM | None  # slope as a column (None without segments)
    scale_col: ca.DM | None  # (n_terms, 1) S of each term (None without terms)


def _pwl_segments(net: Network, scope: _Scope, layout: Layout) -> _PwlSegments:
    """The segments of the owned generators' piecewise-linear costs, scaled."""
    pwl, segments, nc = net.gens.pwl, scope.pwl_segments, scope.pwl_terms.size
    if pwl is None or not nc:
        return _PwlSegments(
            term=np.zeros(0, dtype=int), x=np.zeros((layout.pg.shape[0], 0), dtype=int),
            slope=np.zeros(0), lb=np.zeros(0), slope_col=None, scale_col=None,
        )
    term_pos = -np.ones(pwl.n, dtype=int)
    term_pos[scope.pwl_terms] = np.arange(nc)
    seg_term = term_pos[pwl.term[segments]]
    seg_gen = np.searchsorted(scope.gens, pwl.gen[pwl.term[segments]])
    seg_x = np.where(pwl.reactive[pwl.term[segments]], layout.qg[:, seg_gen],
                     layout.pg[:, seg_gen])
    term_scale = pwl_scales(net)[scope.pwl_terms]
    seg_slope = pwl.slope[segments] / term_scale[seg_term]
    return _PwlSegments(
        term=seg_term,
        x=seg_x,
        slope=seg_slope,
        lb=pwl.intercept[segments] / term_scale[seg_term],
        slope_col=_col(seg_slope),
        scale_col=_col(term_scale),
    )


def _end_powers(y: ca.SX, layout: Layout, ends: _Ends, k: int) -> tuple[ca.SX, ca.SX]:
    """P and Q leaving each branch end at interval k (p.u.)."""
    vmk, vak = y[layout.vm[k].tolist()], y[layout.va[k].tolist()]
    vma, vmb = vmk[ends.ia.tolist()], vmk[ends.ib.tolist()]
    dth = vak[ends.ia.tolist()] - vak[ends.ib.tolist()]
    vv = vma * vmb
    p_end = vma**2 * ends.ys_re + vv * (ends.ym_re * ca.cos(dth) + ends.ym_im * ca.sin(dth))
    q_end = -(vma**2) * ends.ys_im + vv * (ends.ym_re * ca.sin(dth) - ends.ym_im * ca.cos(dth))
    return p_end, q_end


def _balances(
    y: ca.SX,
    layout: Layout,
    par: _Params,
    inj: _Injections,
    ends: _Ends,
    powers: list[tuple[ca.SX, ca.SX]],
    dt_h: float,
) -> tuple[list[ca.SX], list[ca.SX]]:
    """Per interval, the owned buses' P state equations and Q balances (``powers``: the
    branch ends' P and Q of each interval)."""
    n_own = layout.x.shape[1]
    p_bal, q_bal = [], []
    for k, (p_end, q_end) in enumerate(powers):
        vmk = y[layout.vm[k].tolist()]
        pgk, qgk = y[layout.pg[k].tolist()], y[layout.qg[k].tolist()]
        pvgk = _with_steps(y[layout.pvg[k].tolist()], y, layout, k)
        vm_own = vmk[:n_own]
        p_calc = ca.mtimes(ends.inc, p_end) + inj.gsh * vm_own**2
        q_calc = ca.mtimes(ends.inc, q_end) - inj.bsh * vm_own**2
        x_next = y[layout.x[k].tolist()]
        x_prev = par.x0 if k == 0 else y[layout.x[k - 1].tolist()]
        p_inj = ca.mtimes(inj.gen_inc, pgk) + ca.mtimes(inj.dc_inc, pvgk) + par.pfix[k, :].T
        q_inj = (ca.mtimes(inj.gen_inc, qgk) + ca.mtimes(inj.dc_inc, inj.tan_phi * pvgk)
                 + par.qfix[k, :].T)
        if inj.st_inc is not None and layout.ch is not None and layout.dis is not None \
                and layout.qst is not None:  # the batteries: discharge minus charge, and Q
            net_k = y[layout.dis[k].tolist()] - y[layout.ch[k].tolist()]
            p_inj = p_inj + ca.mtimes(inj.st_inc, net_k)
            q_inj = q_inj + ca.mtimes(inj.st_inc, y[layout.qst[k].tolist()])
        p_bal.append(p_inj - p_calc - (x_next - x_prev) / dt_h)
        q_bal.append(q_inj - q_calc)
    return p_bal, q_bal


def _ramps(y: ca.SX, layout: Layout, par: _Params, ramp_gens: np.ndarray, dt_h: float
           ) -> list[ca.SX]:
    """Per interval, (Pg[k] - Pg[k-1]) / dT of the generators with a ramp limit (k = 0
    against the last applied set-point)."""
    ramp = []
    for k in range(layout.pg.shape[0]):
        pgk = y[layout.pg[k].tolist()]
        prev = par.pg_prev if k == 0 else y[layout.pg[k - 1].tolist()]
        ramp.append((_pick(pgk, ramp_gens) - _pick(prev, ramp_gens)) / dt_h)
    return ramp


def _flows(powers: list[tuple[ca.SX, ca.SX]], limited: np.ndarray) -> list[ca.SX]:
    """Per interval, |S|^2 = P^2 + Q^2 of the branch ends with a rating (``powers``: the
    ends' P and Q of each interval)."""
    return [_pick(p_end, limited) ** 2 + _pick(q_end, limited) ** 2 for p_end, q_end in powers]


def _angle_differences(y: ca.SX, layout: Layout, angles: _Angles) -> list[ca.SX]:
    """Per interval, Va_f - Va_t of the angle-limited branches."""
    out = []
    for k in range(layout.va.shape[0]):
        vak = y[layout.va[k].tolist()]
        out.append(_pick(vak, angles.from_loc) - _pick(vak, angles.to_loc))
    return out


def _pwl_rows(y: ca.SX, layout: Layout, pwl: _PwlSegments, base_mva: float) -> list[ca.SX]:
    """Per interval, u[term] - slope X of each piecewise-linear cost segment (scaled)."""
    rows = []
    for k in range(layout.cc.shape[0]):
        if pwl.slope_col is not None:
            cck = y[layout.cc[k].tolist()]
            x_seg = y[pwl.x[k].tolist()] * base_mva
            rows.append(_pick(cck, pwl.term) - pwl.slope_col * x_seg)
        else:
            rows.append(ca.SX(0, 1))
    return rows


def _objective(
    y: ca.SX, layout: Layout, par: _Params, costs: _Costs, pwl: _PwlSegments, base_mva: float,
    bid_gens: np.ndarray, dt_h: float,
) -> ca.SX:
    """The cost over the horizon ($/h, unscaled): per interval the generators' polynomial P
    and Q costs, their piecewise-linear cost variables, the participants' bids and steps,
    the participant generators' offers and steps, the batteries' wear (less the value of
    what they hold at the end)."""
    cost = 0
    for k in range(layout.pg.shape[0]):
        pgk, qgk = y[layout.pg[k].tolist()], y[layout.qg[k].tolist()]
        pvgk = y[layout.pvg[k].tolist()]
        pg_mw, pvg_mw = pgk * base_mva, pvgk * base_mva
        cost += ca.sum1(costs.c2 * pg_mw**2 + par.c1[k, :].T * pg_mw + costs.c0)
        if costs.q is not None:
            qc2, qc1, qc0 = costs.q
            qg_mvar = qgk * base_mva
            cost += ca.sum1(qc2 * qg_mvar**2 + qc1 * qg_mvar + qc0)
        if pwl.scale_col is not None:
            cost += ca.sum1(pwl.scale_col * y[layout.cc[k].tolist()])
        cost += ca.sum1(par.bid_a[k, :].T * pvg_mw**2 + par.bid_b[k, :].T * pvg_mw
                        + par.bid_c[k, :].T)
        if layout.seg is not None and par.step_price is not None and layout.seg.shape[1]:
            cost += ca.dot(par.step_price[k, :].T, y[layout.seg[k].tolist()] * base_mva)
        if par.offer_a is not None and par.offer_c is not None:
            pb_mw = _pick(pgk, bid_gens) * base_mva
            cost += ca.sum1(par.offer_a[k, :].T * pb_mw**2 + par.offer_c[k, :].T)
        if par.wear is not None and layout.dis is not None:
            cost += ca.dot(par.wear[k, :].T, y[layout.dis[k].tolist()] * base_mva)
        if layout.gseg is not None and par.gen_step_price is not None:
            cost += ca.dot(par.gen_step_price[k, :].T, y[layout.gseg[k].tolist()] * base_mva)
    if par.soc_value is not None and layout.soc is not None:
        # What is left at the end is worth soc_value $/MWh: in J's units ($/h summed over
        # the intervals) that is its value in $ / dT.
        cost -= ca.dot(par.soc_value, y[layout.soc[-1].tolist()] * base_mva) / dt_h
    return cost


def _with_steps(pvgk: ca.SX, y: ca.SX, layout: Layout, k: int) -> ca.SX:
    """The owned participants' virtual generation of interval k: ``pvgk`` (the quadratic
    bids' part) plus each one's bid steps (unchanged without steps)."""
    nd = layout.pvg.shape[1]
    if layout.seg is None or not nd:
        return pvgk
    steps = ca.reshape(y[layout.seg[k].tolist()], layout.seg.shape[1] // nd, nd)
    return pvgk + ca.sum1(steps).T


def _apparent(y: ca.SX, layout: Layout, rated: np.ndarray) -> list[ca.SX]:
    """Per interval, P^2 + Q^2 (p.u.) of the generators with an inverter rating."""
    out = []
    for k in range(layout.pg.shape[0]):
        pgk, qgk = y[layout.pg[k].tolist()], y[layout.qg[k].tolist()]
        out.append(_pick(pgk, rated) ** 2 + _pick(qgk, rated) ** 2)
    return out


def _gen_step_rows(y: ca.SX, layout: Layout, bid_gens: np.ndarray) -> list[ca.SX]:
    """Per interval, Pg - sum_j s_j of each owned participant generator (its P less the
    steps of its offer taken)."""
    assert layout.gseg is not None
    nb = bid_gens.size
    out = []
    for k in range(layout.pg.shape[0]):
        steps = ca.reshape(y[layout.gseg[k].tolist()], layout.gseg.shape[1] // nb, nb)
        out.append(_pick(y[layout.pg[k].tolist()], bid_gens) - ca.sum1(steps).T)
    return out


def _storage_rows(y: ca.SX, layout: Layout, par: _Params, st: Storage, scope: _Scope,
                  dt_h: float) -> tuple[list[ca.SX], list[ca.SX], list[ca.SX]]:
    """Per interval, the batteries' state-of-charge equations soc[k+1] - soc[k] - dT (eta_c
    P_ch - P_dis / eta_d) = 0, the products P_ch P_dis (never both at once) and, for the
    rated ones, (P_dis - P_ch)^2 + Q^2."""
    assert layout.ch is not None and layout.dis is not None and layout.qst is not None
    assert layout.soc is not None and par.soc0 is not None
    eta_c = _col(st.charge_efficiency[scope.sts])
    eta_d = _col(st.discharge_efficiency[scope.sts])
    soc_rows, exclusive, rated = [], [], []
    for k in range(layout.soc.shape[0]):
        ch, dis = y[layout.ch[k].tolist()], y[layout.dis[k].tolist()]
        prev = par.soc0 if k == 0 else y[layout.soc[k - 1].tolist()]
        soc_rows.append(y[layout.soc[k].tolist()] - prev - dt_h * (eta_c * ch - dis / eta_d))
        exclusive.append(ch * dis)
        net_k = _pick(dis, scope.rated_sts) - _pick(ch, scope.rated_sts)
        rated.append(net_k**2 + _pick(y[layout.qst[k].tolist()], scope.rated_sts) ** 2)
    return soc_rows, exclusive, rated


def _stacked(families: list[list[ca.SX]], sizes: list[int], T: int,
             named: dict[str, int] | None = None) -> tuple[ca.SX, ConstraintRows]:
    """g from the constraint families (each a list over the intervals, ``sizes`` rows per
    interval), family-major: all P balances (k = 0..T-1), then all Q balances, ..."""
    g = ca.densify(ca.vertcat(*[e for fam in families for e in fam]))
    starts = np.cumsum([0] + [T * s for s in sizes])
    idx = [starts[i] + np.arange(T * s).reshape(T, s) for i, s in enumerate(sizes)]
    rows = ConstraintRows(
        p_balance=idx[0], q_balance=idx[1], ramp=idx[2], flow=idx[3], angle=idx[4],
        pwl=idx[5],
        n=int(starts[-1]),
        **{name: idx[i] for name, i in (named or {}).items()},
    )
    return g, rows
