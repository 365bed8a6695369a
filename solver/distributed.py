"""What ALADIN and ADMM share: the partition into control areas and the distributed solver.

``partition`` cuts the network into its areas (``Buses.area``) and builds the consensus rows
between each area's copies of its neighbours' boundary voltages and their owners
(``Partition``; ``check_area_map`` refuses a bad area map first; ``admittance_weight``
weighs each row by its tie lines' admittance, clipped to ``ADMITTANCE_CAP``).
``DistributedSolver`` holds the partition, the compiled area agents on an executor
(``solver.agents``), the per-solve cost scale (``auto_cost_scale``), the result assembly
and the shifted warm start (``AladinWarm``): ``solver.aladin.AladinSolver`` and
``solver.admm.AdmmSolver`` are its two solvers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from solver.agents import AgentSpec, LocalStep, make_executor
from solver.centralized import IpoptSettings
from solver.formulation import EmpcModel, build_model
from solver.inputs import EmpcInputs
from solver.network import CaseError, Network
from solver.results import EmpcResult, assemble


@dataclass(frozen=True)
class Partition:
    """Areas, their buses, and the consensus rows between copies and owners."""

    areas: tuple[int, ...]
    buses: tuple[np.ndarray, ...]  # global bus indices per area
    models: tuple[EmpcModel, ...]  # only used for layouts on the coordinator side
    consensus: tuple[sp.csr_matrix, ...]  # A_i (n_cons x n_y_i)
    cons_k: np.ndarray  # interval of each consensus row
    cons_pair: np.ndarray  # (copy, quantity) pair id of each row
    n_cons: int
    # Per row: the series admittance |1 / (r + jx)| (p.u.) of the tie lines between the
    # copied bus and the copying area's own buses.
    cons_admittance: np.ndarray


def check_area_map(net: Network, areas: dict[int, np.ndarray] | None = None) -> None:
    """A clear error for a bad area map, before any solve."""
    area = net.buses.area
    if area.shape != (net.n_bus,):
        raise CaseError(f"{net.name}: area map has {area.size} entries for {net.n_bus} buses")
    if np.any(area <= 0):
        k = int(np.flatnonzero(area <= 0)[0])
        raise CaseError(f"{net.name}: bus {net.buses.ids[k]} has no area (area {area[k]})")
    if len(np.unique(area)) < 2:
        raise CaseError(f"{net.name}: distributed solve needs at least 2 areas, the map has 1")


def partition(net: Network, T: int, dt_h: float) -> Partition:
    check_area_map(net)
    amap = net.areas()
    areas = tuple(sorted(amap))
    models = tuple(build_model(net, T, dt_h, amap[a]) for a in areas)
    owner = np.empty(net.n_bus, dtype=int)
    pos_in_owner = np.empty(net.n_bus, dtype=int)
    for i, a in enumerate(areas):
        owner[amap[a]] = i
        pos_in_owner[amap[a]] = np.arange(amap[a].size)
    rows_i: list[list[int]] = [[] for _ in areas]
    cols_i: list[list[int]] = [[] for _ in areas]
    vals_i: list[list[float]] = [[] for _ in areas]
    cons_k, cons_pair, cons_adm = [], [], []
    br = net.branches
    y_series = 1.0 / np.abs(br.r_pu + 1j * br.x_pu)
    r, pair = 0, 0
    for i, m in enumerate(models):
        n_own = m.owned.size
        own_i = owner == i
        for c, bus in enumerate(m.copies):
            o = owner[bus]
            mo = models[o]
            ties = ((br.f == bus) & own_i[br.t]) | ((br.t == bus) & own_i[br.f])
            adm = float(y_series[ties].sum())
            for q in ("vm", "va"):
                mine, theirs = getattr(m.layout, q), getattr(mo.layout, q)
                for k in range(T):
                    rows_i[i].append(r)
                    cols_i[i].append(int(mine[k, n_own + c]))
                    vals_i[i].append(1.0)
                    rows_i[o].append(r)
                    cols_i[o].append(int(theirs[k, pos_in_owner[bus]]))
                    vals_i[o].append(-1.0)
                    cons_k.append(k)
                    cons_pair.append(pair)
                    cons_adm.append(adm)
                    r += 1
                pair += 1
    consensus = tuple(
        sp.csr_matrix((vals_i[i], (rows_i[i], cols_i[i])), shape=(r, models[i].layout.n))
        for i in range(len(areas))
    )
    return Partition(
        areas=areas,
        buses=tuple(amap[a] for a in areas),
        models=models,
        consensus=consensus,
        cons_k=np.array(cons_k, dtype=int),
        cons_pair=np.array(cons_pair, dtype=int),
        n_cons=r,
        cons_admittance=np.array(cons_adm),
    )


# The weights' admittance range: 1 to 1e3 p.u. Past it (the synthetic feeders' trunk ties,
# 2e3-3e4 p.u.) consensus reached 2e-8 in 7 iterations on the 300-bus feeder but the
# stopping test never held (the local solves' accuracy under rho y^0.5 = 1e7); with the cap
# it converged in 15 (unit weights: not in 50).
ADMITTANCE_CAP = 1e3


def admittance_weight(part: Partition, power: float) -> np.ndarray:
    """Per consensus row min(max(1, y), ADMITTANCE_CAP)^power, y its tie lines' series
    admittance (p.u.)."""
    return np.clip(part.cons_admittance, 1.0, ADMITTANCE_CAP) ** power


def auto_cost_scale(net: Network, inp: EmpcInputs) -> float:
    """baseMVA x the mean marginal cost at mid dispatch ($/MWh): makes multipliers O(1)."""
    g = net.gens
    lo = np.where(np.isfinite(g.pmin_mw), g.pmin_mw, 0.0)
    hi = np.where(np.isfinite(g.pmax_mw), g.pmax_mw, lo)  # Inf: no limit, take Pmin
    mid = np.clip((lo + hi) / 2, 0, None)
    c1 = np.where(g.price_following, float(np.mean(inp.price_usd_per_mwh)), g.c1)
    each = np.abs(2 * g.c2 * mid + c1)
    if g.pwl is not None:  # a piecewise-linear P cost: its mean slope
        p_terms = np.flatnonzero(~g.pwl.reactive)
        slope = np.bincount(g.pwl.term, np.abs(g.pwl.slope), g.pwl.n)
        count = np.bincount(g.pwl.term, None, g.pwl.n)
        np.add.at(each, g.pwl.gen[p_terms], slope[p_terms] / count[p_terms])
    marginal = float(np.mean(each))
    return net.base_mva * max(marginal, 1.0)


@dataclass(frozen=True)
class AladinWarm:
    """A distributed solve's last iterate, the next MPC step's warm start (ADMM's mu: nan)."""

    z: tuple[np.ndarray, ...]
    lam: np.ndarray
    rho: float
    mu: float
    cost_scale: float

class DistributedSolver:
    """What ALADIN and ADMM share: the partition, the compiled area agents on an executor,
    the per-solve cost scale, the result assembly and the shifted warm start."""

    method = "distributed"

    def __init__(
        self,
        net: Network,
        T: int,
        dt_h: float,
        ipopt: IpoptSettings,
        executor: str = "serial",
        ray_address: str | None = None,
        cost_scale: float | None = None,
        sigma_uncoupled: float = 1.0,
        prox_admittance_power: float = 0.0,
        loose_tol: float | None = None,
    ) -> None:
        """``sigma_uncoupled``: weight of the proximal term on the variables no consensus row
        touches (ALADIN keeps 1; ADMM drops it, as consensus ADMM has none);
        ``prox_admittance_power``: the consensus variables' weight is
        :func:`admittance_weight` of their rows (ADMM keeps 0: weight 1); ``loose_tol``:
        the agents' IPOPT tol for the warm solves asked to be loose (None: none are)."""
        self.net, self.T, self.dt_h = net, T, dt_h
        check_area_map(net)
        self.fixed_scale = cost_scale
        self.cost_scale = self.fixed_scale or 1.0  # set per solve unless fixed
        self.part = partition(net, T, dt_h)
        p = self.part
        self.rows_of = [np.unique(a.tocoo().row) for a in p.consensus]
        # All areas' consensus rows side by side: sum_i A_i y_i = A y (the coordinator's A).
        self.consensus = sp.hstack(p.consensus, format="csc")
        self.sigma = sigma = [np.full(m.layout.n, sigma_uncoupled) for m in p.models]
        weight = admittance_weight(p, prox_admittance_power)
        for sig, a in zip(sigma, p.consensus, strict=True):
            coo = a.tocoo()
            sig[coo.col] = 0.0
            np.maximum.at(sig, coo.col, weight[coo.row])
        builders = [
            (
                AgentSpec(area, net, buses, T, dt_h, ipopt, loose_tol),
                p.consensus[i][self.rows_of[i]],
                sigma[i],
            )
            for i, (area, buses) in enumerate(zip(p.areas, p.buses, strict=True))
        ]
        self.executor_kind = executor
        self.pool = make_executor(executor, builders, ray_address)

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> DistributedSolver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _begin(self, inp: EmpcInputs, warm: bool = False) -> list[np.ndarray]:
        """Send the step's data to the agents (``warm``: an MPC step after the last one, so
        their first local solves start warm); returns their flat starts."""
        p = self.part
        self.cost_scale = self.fixed_scale or auto_cost_scale(self.net, inp)
        starts = self.pool.call("set_inputs", [(inp, self.cost_scale, warm) for _ in p.areas])
        # The step's variable bounds and constraint bounds of all areas, stacked.
        box = [m.bounds(inp) for m in p.models]
        gbox = [m.g_bounds(inp) for m in p.models]
        self._lo, self._hi = (np.concatenate([b[j] for b in box]) for j in (0, 1))
        self._lbg, self._ubg = (np.concatenate([b[j] for b in gbox]) for j in (0, 1))
        return [np.asarray(x) for x in starts]

    def _communication_seconds(self, t_local: float, steps: list[LocalStep]) -> float:
        """Wall time of the local phase not spent in the local solves themselves: the
        slowest one with parallel executors, all of them with the serial one."""
        times = [st.seconds for st in steps]
        busy = sum(times) if self.executor_kind == "serial" else max(times)
        return max(t_local - busy, 0.0)

    @staticmethod
    def _local_failure(steps: list[LocalStep], it: int) -> str:
        st = next(st for st in steps if st.status != "optimal")
        return (
            f"area {st.area}: local NLP failed at iteration {it}: IPOPT "
            f"{st.ipopt_message} ({st.status})"
        )

    def _result(
        self, inp: EmpcInputs, steps: list[LocalStep], kappa: list[np.ndarray],
        z: list[np.ndarray], lam: np.ndarray, rho: float, mu: float, status: str, message: str,
        iterations: int, seconds: float, cons_viol: float, history: tuple[dict[str, float], ...],
    ) -> EmpcResult:
        net, T, p = self.net, self.T, self.part
        n, ng, nd = net.n_bus, net.gens.n, net.demand.n
        vm, va = np.ones((T, n)), np.zeros((T, n))
        pg, qg, pvg = np.zeros((T, ng)), np.zeros((T, ng)), np.zeros((T, nd))
        ns = 0 if net.storage is None else net.storage.n
        storage = tuple(np.zeros((T, ns)) for _ in range(4))  # P_ch, P_dis, Q, soc (p.u.)
        x = np.zeros((T, n))
        lam_p, lam_q = np.full((T, n), np.nan), np.full((T, n), np.nan)
        objective = np.nan
        if steps and len(steps) == len(p.models):
            objective = sum(st.f for st in steps)
            for i, (m, st) in enumerate(zip(p.models, steps, strict=True)):
                y, lay, own = st.y, m.layout, m.owned.size
                vm[:, m.owned] = y[lay.vm[:, :own]]
                va[:, m.owned] = y[lay.va[:, :own]]
                pg[:, m.gens] = y[lay.pg]
                qg[:, m.gens] = y[lay.qg]
                pvg[:, m.dcs] = m.vg_pu(y)
                for whole, part in zip(storage, m.storage_pu(y), strict=True):
                    whole[:, m.sts] = part
                x[:, m.owned] = y[lay.x]
                if kappa:
                    lam_p[:, m.owned] = kappa[i][m.rows.p_balance]
                    lam_q[:, m.owned] = kappa[i][m.rows.q_balance]
        return assemble(
            net, inp, status=status, method=self.method, objective=objective,
            iterations=iterations, solve_seconds=seconds, consensus_violation=cons_viol,
            vm_pu=vm, va_rad=va, pg_pu=pg, qg_pu=qg, pvg_pu=pvg, x_pu_h=x,
            lam_p=lam_p, lam_q=lam_q, cost_scale=self.cost_scale, history=history,
            message=message,
            warm=AladinWarm(z=tuple(z), lam=lam, rho=rho, mu=mu, cost_scale=self.cost_scale),
            storage_pu=storage, soc0_mwh=p.models[0].soc0_mwh(inp),
        )

    def shifted(self, result: EmpcResult) -> AladinWarm:
        """Warm start for the next MPC step: z and lambda moved one interval earlier."""
        w: AladinWarm = result.warm
        p = self.part
        z = tuple(m.shift(zi) for m, zi in zip(p.models, w.z, strict=True))
        lam = w.lam.copy()
        if self.T > 1:
            table = np.empty((self.T, p.cons_pair.max() + 1), dtype=int)
            table[p.cons_k, p.cons_pair] = np.arange(p.n_cons)
            lam[table[:-1]] = w.lam[table[1:]]
        return AladinWarm(z=z, lam=lam, rho=w.rho, mu=w.mu, cost_scale=w.cost_scale)
