"""Synthetic radial feeders (solver.synthetic): tree, areas, seeds, the day scaled from
lebanon13, the spec string, a power flow against PYPOWER and EMPC solves."""

from __future__ import annotations

import dataclasses
import time
from functools import cache

import numpy as np
import pytest
from conftest import area_is_connected, assert_matches_centralized
from pypower.api import ppoption, runpf

from solver.aladin import AladinSolver
from solver.cases import case_profiles_path, load_case, load_case_with_day
from solver.inputs import Profiles, peak_index, read_profiles, window
from solver.mpc import make_solver
from solver.network import CaseError, Network, islanded_buses
from solver.powerflow import solve_power_flow
from solver.synthetic import radial_feeder, tree_areas


@cache
def _feeder(n: int, k: int, seed: int = 0) -> tuple[Network, Profiles]:
    return radial_feeder(n, k, seed)


@cache
def _lebanon13() -> tuple[Network, Profiles]:
    net = load_case("lebanon13")
    return net, read_profiles(case_profiles_path("lebanon13"), net)


def _same(a: object, b: object) -> bool:
    """Deep equality of the plain data (dataclasses of arrays, tuples, numbers)."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


@pytest.mark.parametrize(
    ("n", "k", "seed"), [(2, 1, 0), (13, 2, 0), (40, 3, 1), (100, 4, 2), (300, 10, 3),
                         (1000, 10, 0), (1000, 25, 4)]
)
def test_tree_with_connected_balanced_areas(n, k, seed):
    net, _ = _feeder(n, k, seed)
    br = net.branches
    assert net.n_bus == n and br.n == n - 1  # a tree: N - 1 branches, all buses reached
    assert islanded_buses(net).size == 0
    np.testing.assert_array_equal(np.sort(br.t), np.arange(1, n))  # one parent per bus
    assert np.all(br.f < br.t)  # parents first
    assert net.ref_bus == 0 and net.gens.bus.tolist() == [0] and net.gens.price_following.all()
    area = net.buses.area
    assert sorted(np.unique(area).tolist()) == list(range(1, k + 1)) and area[0] == 1
    sizes = np.bincount(area)[1:]
    assert 0.4 * n / k <= sizes.min() and sizes.max() <= 1.6 * n / k, sizes
    inside = area[br.f] == area[br.t]
    assert np.sum(~inside) == k - 1  # connected parts of a tree: K - 1 tie lines
    for a in range(1, k + 1):
        members = np.flatnonzero(area == a)
        assert area_is_connected(net, members), f"area {a}"


def test_tree_areas_rejects_and_splits():
    parent = np.r_[-1, np.arange(9)]  # a 10-bus line
    np.testing.assert_array_equal(tree_areas(parent, 2), [1] * 5 + [2] * 5)
    np.testing.assert_array_equal(tree_areas(parent, 1), np.ones(10))
    with pytest.raises(CaseError, match="cannot split 10 buses into 11 areas"):
        tree_areas(parent, 11)


def test_same_seed_same_feeder_other_seed_other_feeder():
    a_net, a_prof = radial_feeder(60, 3, 5)
    b_net, b_prof = radial_feeder(60, 3, 5)
    assert _same(a_net, b_net) and _same(a_prof, b_prof)
    c_net, c_prof = radial_feeder(60, 3, 6)
    assert not np.array_equal(a_net.branches.f, c_net.branches.f)
    assert not np.array_equal(a_net.loads.bus, c_net.loads.bus)
    assert not _same(a_prof.load_p_mw, c_prof.load_p_mw)
    # K changes only the split: the same feeder, other areas.
    d_net, d_prof = radial_feeder(60, 5, 5)
    assert _same(dataclasses.replace(d_net.buses, area=a_net.buses.area), a_net.buses)
    assert _same(d_net.branches, a_net.branches) and _same(d_prof, a_prof)
    assert np.unique(d_net.buses.area).size == 5


def test_feeder_is_scaled_from_lebanon13():
    net, prof = _feeder(300, 10)
    t_net, t_prof = _lebanon13()
    n = net.n_bus
    # Loads on most buses, total growing with N at lebanon13's 0.5 MW per bus.
    assert 0.7 * (n - 1) <= net.loads.n <= 0.9 * (n - 1)
    peak = prof.load_p_mw.sum(axis=1).max()
    assert 0.8 * 0.5 * (n - 1) <= peak <= 1.2 * 0.5 * (n - 1)
    # Each load follows one lebanon13 load's shape (and power factor), scaled to its size.
    t_shape = t_prof.load_p_mw / t_net.loads.p_mw
    for j in range(net.loads.n):
        shape = prof.load_p_mw[:, j] / net.loads.p_mw[j]
        err = np.abs(t_shape - shape[:, None]).max(axis=0)
        i = int(np.argmin(err))
        assert err[i] <= 2e-5 / net.loads.p_mw[j] + 1e-6
        assert net.loads.q_mvar[j] / net.loads.p_mw[j] == pytest.approx(
            t_net.loads.q_mvar[i] / t_net.loads.p_mw[i], rel=1e-4)
    # PV on a share of the buses, following PV1 or PV2 scaled to its capacity.
    assert 0.1 * n <= net.solar.n <= 0.3 * n
    t_pv = t_prof.solar_p_mw / t_net.solar.p_max_mw
    for s in range(net.solar.n):
        err = np.abs(t_pv - (prof.solar_p_mw[:, s] / net.solar.p_max_mw[s])[:, None]).max(0)
        assert err.min() <= 1e-5 / net.solar.p_max_mw[s]
    # Participants on a share of the loads, as lebanon13's: 20 %, the load's power factor.
    d = net.demand
    assert 0.3 * net.loads.n <= d.n <= 0.7 * net.loads.n
    np.testing.assert_array_equal(d.bus, net.loads.bus[d.load])
    np.testing.assert_allclose(d.vg_max_fraction, 0.2)
    np.testing.assert_allclose(d.tan_phi, net.loads.q_mvar[d.load] / net.loads.p_mw[d.load])
    assert d.ids[0] == "DC" + net.loads.ids[d.load[0]][1:]
    # Each bids its template's DCi: B(t) x a factor in [0.95, 1.05], and A / its size (the
    # same marginal cost for giving up the same fraction of its load).
    for j in range(d.n):
        ratio = prof.bid_b[:, j : j + 1] / t_prof.bid_b
        i = int(np.argmin(ratio.std(axis=0)))
        assert ratio[:, i].std() <= 1e-6 and 0.95 <= ratio[0, i] <= 1.05
        p_tpl = t_net.loads.p_mw[t_net.demand.load[i]]
        size = net.loads.p_mw[d.load[j]]
        np.testing.assert_allclose(prof.bid_a[:, j] * size, t_prof.bid_a[:, i] * p_tpl,
                                   rtol=1e-4)
    # The day and the price as shipped; the bus energy state as lebanon13's.
    assert prof.timestamps == t_prof.timestamps and prof.step_minutes == 5.0
    np.testing.assert_array_equal(prof.price_usd_per_mwh, t_prof.price_usd_per_mwh)
    assert net.buses.energy_max_pu_h[0] == 0 and np.all(net.buses.energy_max_pu_h[1:] == 2e-4)
    assert np.all(net.buses.energy_min_pu_h == 0) and net.base_mva == t_net.base_mva
    # The import carries the feeder: lebanon13's limits for its 6 MW, scaled to this peak.
    g = net.gens
    assert g.pmax_mw[0] == pytest.approx(10 / 6 * peak) and g.pmin_mw[0] == pytest.approx(
        -0.5 * peak)
    assert g.c2[0] * 2 * peak == pytest.approx(6.0)
    # Line ratings cover the subtree's peak; branch impedances stay positive.
    assert np.all(net.branches.rate_a_mva >= 0.5) and np.all(net.branches.r_pu > 0)
    assert net.branches.rate_a_mva[0] >= 1.25 * peak


def test_spec_string_loads_the_feeder_and_its_day(tmp_path, monkeypatch):
    monkeypatch.setenv("DEMPC_CACHE_DIR", str(tmp_path))
    net, prof = _feeder(40, 3, 7)
    assert _same(load_case("synthetic:40:3:7"), net)
    assert _same(load_case("synthetic:40:3"), _feeder(40, 3, 0)[0])  # seed 0 by default
    path = case_profiles_path("synthetic:40:3:7")
    assert path.parent == tmp_path and path.suffix == ".csv"
    assert _same(read_profiles(path, net), prof)  # the CSV holds the day exactly
    assert case_profiles_path("synthetic:40:3:7") == path  # written once
    assert _same(load_case_with_day("synthetic:40:3:7")[1], prof)
    t_net, t_prof = _lebanon13()
    assert _same(load_case_with_day("lebanon13")[1], t_prof)  # the one way for every case
    assert net.name == "synthetic-40-3-7" and net.source == "synthetic:40:3:7"


@pytest.mark.parametrize(
    ("spec", "rule"),
    [
        ("synthetic:5:10", "K = 10 areas for N = 5 buses"),
        ("synthetic:x", "expected synthetic:N:K"),
        ("synthetic:10:x", "not integers"),
        ("synthetic:1:1", "N = 1 buses"),
        ("synthetic:10:0", "K = 0 areas"),
        ("synthetic:10:2:-1", "seed -1 is negative"),
        ("synthetic:10:2:3:4", "expected synthetic:N:K"),
        ("synthetic:30000:2", "N = 30000 buses"),
    ],
)
def test_bad_specs_name_the_spec_and_the_rule(spec, rule):
    for call in (load_case, case_profiles_path, load_case_with_day):
        with pytest.raises(CaseError) as err:
            call(spec)
        msg = str(err.value)
        assert msg.startswith(f"{spec}: ") and rule in msg
        assert "2 <= N <= 20000" in msg and "1 <= K <= N/2" in msg


def _peak_injections(net: Network, prof: Profiles) -> tuple[np.ndarray, np.ndarray, int]:
    k = peak_index(prof)
    n = net.n_bus
    p, q = np.zeros(n), np.zeros(n)
    np.add.at(p, net.loads.bus, -prof.load_p_mw[k])
    np.add.at(q, net.loads.bus, -prof.load_q_mvar[k])
    np.add.at(p, net.solar.bus, prof.solar_p_mw[k])
    return p, q, k


def _ppc(net: Network, p_mw: np.ndarray, q_mvar: np.ndarray) -> dict:
    """The network at these net injections as a PYPOWER case (PV as negative load)."""
    n, br, b = net.n_bus, net.branches, net.buses
    bus = np.zeros((n, 13))
    bus[:, 0] = b.ids + 1
    bus[:, 1] = 1
    bus[net.ref_bus, 1] = 3
    bus[:, 2], bus[:, 3] = -p_mw, -q_mvar
    bus[:, 6], bus[:, 7], bus[:, 9] = 1, 1.0, b.base_kv
    bus[:, 10], bus[:, 11], bus[:, 12] = 1, b.vmax_pu, b.vmin_pu
    gen = np.zeros((1, 21))
    gen[0, [0, 3, 4, 5, 6, 7, 8, 9]] = [net.ref_bus + 1, 1e4, -1e4, 1.0, net.base_mva, 1,
                                        net.gens.pmax_mw[0], net.gens.pmin_mw[0]]
    branch = np.zeros((br.n, 13))
    branch[:, 0], branch[:, 1] = b.ids[br.f] + 1, b.ids[br.t] + 1
    branch[:, 2], branch[:, 3], branch[:, 4] = br.r_pu, br.x_pu, br.b_pu
    branch[:, 5], branch[:, 8], branch[:, 9] = br.rate_a_mva, br.tap, br.shift_deg
    branch[:, 10], branch[:, 11], branch[:, 12] = 1, -360, 360
    gencost = np.array([[2, 0, 0, 3, net.gens.c2[0], 40.0, 0.0]])
    return {"version": "2", "baseMVA": net.base_mva, "bus": bus, "gen": gen, "branch": branch,
            "gencost": gencost}


@pytest.mark.parametrize(("n", "k"), [(100, 4), (1000, 10)])
def test_peak_power_flow_matches_pypower_and_keeps_voltage_limits(n, k):
    net, prof = _feeder(n, k)
    p, q, _ = _peak_injections(net, prof)
    res = solve_power_flow(net, p, q, np.ones(n), np.zeros(0, int), tol=1e-10)
    assert res.converged and res.iterations <= 10
    ref, success = runpf(_ppc(net, p, q), ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-10))
    assert success
    assert np.max(np.abs(res.vm_pu - ref["bus"][:, 7])) <= 1e-6
    assert np.max(np.abs(res.va_deg - ref["bus"][:, 8])) <= 1e-5
    assert res.p_inj_mw[0] == pytest.approx(ref["gen"][0, 1], abs=1e-6)
    # Sized for the peak: |V| within limits with no flexibility used, losses a few %.
    assert 0.9 <= res.vm_pu.min() and res.vm_pu.max() <= 1.0 + 1e-9
    loss = res.p_inj_mw.sum() / prof.load_p_mw[peak_index(prof)].sum()
    assert 0.01 <= loss <= 0.06


def test_whole_day_power_flows_keep_voltage_limits():
    net, prof = _feeder(100, 4)
    n = net.n_bus
    for k in range(0, prof.n, 3):
        p, q = np.zeros(n), np.zeros(n)
        np.add.at(p, net.loads.bus, -prof.load_p_mw[k])
        np.add.at(q, net.loads.bus, -prof.load_q_mvar[k])
        np.add.at(p, net.solar.bus, prof.solar_p_mw[k])
        res = solve_power_flow(net, p, q, np.ones(n), np.zeros(0, int))
        assert res.converged and 0.9 <= res.vm_pu.min() and res.vm_pu.max() <= 1.1, k


def test_centralized_mpc_step_of_100_buses_4_areas():
    net, prof = _feeder(100, 4)
    solver = make_solver("centralized", net, 5, prof.step_minutes / 60)
    for k in (peak_index(prof), 216):  # the peak, and 18:00 (price spike: VG clears)
        res = solver.solve(window(net, prof, k, 5))
        assert res.status == "optimal", res.message
        b = net.buses
        assert np.all(res.vm_pu >= b.vmin_pu - 1e-7) and np.all(res.vm_pu <= b.vmax_pu + 1e-7)
        assert res.vm_pu.min() < 0.95  # a feeder's drop, not a copper plate
        assert np.all((res.loss_pct() > 0.5) & (res.loss_pct() < 6))
    assert res.pvg_mw.sum() > 0  # 18:00: the participants give up demand


def _aladin_peak_step_matches_centralized(n: int, k: int, seed: int = 0) -> None:
    """ALADIN's T = 5 step at the feeder's peak meets the centralized solve within 30."""
    net, prof = _feeder(n, k, seed)
    inp = window(net, prof, peak_index(prof), 5)
    ref = make_solver("centralized", net, 5, inp.dt_h).solve(inp)
    assert ref.ok
    with AladinSolver(net, 5, inp.dt_h) as solver:
        res = solver.solve(inp)
    assert_matches_centralized(res, ref, max_iterations=30)


def test_aladin_step_of_40_buses_3_areas_matches_centralized():
    _aladin_peak_step_matches_centralized(40, 3)


@pytest.mark.slow
def test_centralized_mpc_step_of_1000_buses_10_areas_within_60_s():
    net, prof = _feeder(1000, 10)
    t0 = time.perf_counter()
    solver = make_solver("centralized", net, 5, prof.step_minutes / 60)
    res = solver.solve(window(net, prof, peak_index(prof), 5))
    seconds = time.perf_counter() - t0
    assert res.status == "optimal", res.message
    assert np.all(res.vm_pu >= net.buses.vmin_pu - 1e-7)
    assert seconds <= 60, seconds


@pytest.mark.slow
def test_aladin_step_of_100_buses_4_areas_matches_centralized():
    """Measured with the admittance weights: 4.2 s serial (the 2026-12-17 slow run).
    Before them it took 19 iterations, 85 % of its 20 s in the coordination QP: the
    consensus stalled at 2.5e-3 for iterations 2-10 (the substation's area exported at the
    import's lower limit through the stiff trunk tie line) until rho and mu had grown."""
    net, prof = _feeder(100, 4)
    inp = window(net, prof, peak_index(prof), 5)
    ref = make_solver("centralized", net, 5, inp.dt_h).solve(inp)
    with AladinSolver(net, 5, inp.dt_h) as solver:
        res = solver.solve(inp)
    assert res.status == "optimal", res.message
    assert abs(res.objective - ref.objective) / abs(ref.objective) <= 1e-6
    assert np.max(np.abs(res.lmp_usd_per_mwh - ref.lmp_usd_per_mwh)) <= 0.01


@pytest.mark.slow
def test_aladin_step_of_1000_buses_10_areas_matches_centralized():
    """The 1,000-bus, 10-area feeder's T = 5 peak step (17,205 variables) with the defaults (the
    full QP, flipped Hessians as sparse plus low rank). Measured 2026-12-18: 22 iterations,
    48.5 s serial (30 s in the coordination QP; the agents' build 13.5 s besides), gap
    9.1e-9; 72 s for the whole test. With the flipped blocks dense it took 288 s (20
    iterations); before the full QP eliminated its working bounds it reached an export
    corner at iteration 2 and diverged (interior-point and dominant coordinators). The
    time is the benchmark's (``benchmarks/scale.py``); this checks the agreement."""
    _aladin_peak_step_matches_centralized(1000, 10, 1)  # benchmarks/scale.py's feeder
