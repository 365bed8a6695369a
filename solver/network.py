"""The network model: plain data (numpy arrays in frozen dataclasses), no CasADi.

Units: powers in MW / Mvar, impedances in p.u. on ``base_mva``, voltages in p.u., angles in
degrees, energy-state limits in p.u.·h. Every element refers to buses by *index*
(0..n-1); ``bus_ids`` keeps the case's own bus numbers for reports.

The bus admittance matrix follows MATPOWER's ``makeYbus`` (taps, phase shifts, line
charging, bus shunts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


class CaseError(ValueError):
    """A case (or profile) file that cannot be used; the message names the file and place."""


@dataclass(frozen=True)
class Buses:
    ids: np.ndarray  # case bus numbers (int)
    area: np.ndarray  # control area of each bus (int)
    vmin_pu: np.ndarray
    vmax_pu: np.ndarray
    gs_mw: np.ndarray  # shunt conductance, MW consumed at 1 p.u.
    bs_mvar: np.ndarray  # shunt susceptance, Mvar injected at 1 p.u.
    energy_min_pu_h: np.ndarray  # bus energy-state limits x_min (paper eq. xlimits)
    energy_max_pu_h: np.ndarray
    base_kv: np.ndarray
    va_deg: np.ndarray | None = None  # the case's angles; a reference bus is held at its own
    vm_pu: np.ndarray | None = None  # the case's |V| (MATPOWER VM), a solve's starting point

    @property
    def n(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class Branches:
    f: np.ndarray  # from-bus index
    t: np.ndarray  # to-bus index
    r_pu: np.ndarray
    x_pu: np.ndarray
    b_pu: np.ndarray  # total line charging
    rate_a_mva: np.ndarray  # 0 = no limit
    tap: np.ndarray  # off-nominal ratio (1 for lines)
    shift_deg: np.ndarray
    angmin_deg: np.ndarray
    angmax_deg: np.ndarray

    @property
    def n(self) -> int:
        return int(self.f.size)


@dataclass(frozen=True)
class Generators:
    """Controllable generators G_C (the substation import, dispatchable DG)."""

    ids: tuple[str, ...]
    bus: np.ndarray
    pmin_mw: np.ndarray
    pmax_mw: np.ndarray
    qmin_mvar: np.ndarray
    qmax_mvar: np.ndarray
    c2: np.ndarray  # $/MW^2h
    c1: np.ndarray  # $/MWh (default; the price-following import gets the wholesale price)
    c0: np.ndarray  # $/h
    ramp_down_mw_per_h: np.ndarray  # R_min <= 0, -inf = no limit
    ramp_up_mw_per_h: np.ndarray  # R_max >= 0, inf = no limit
    price_following: np.ndarray  # bool: c1 follows the wholesale price profile
    # Reactive power costs qc2 Q^2 + qc1 Q + qc0 ($/Mvar^2h, $/Mvarh, $/h; None = none).
    qc2: np.ndarray | None = None
    qc1: np.ndarray | None = None
    qc0: np.ndarray | None = None
    pwl: PiecewiseCosts | None = None  # piecewise-linear P or Q costs (MATPOWER model 1)
    # (n_gen,) a market participant's generator: its column in ``EmpcInputs.gen_offers``
    # (its P limits and cost come with each run's offer), -1 for the case's own; None: none.
    bid: np.ndarray | None = None
    # (n_gen,) an inverter's rating S: P^2 + Q^2 <= S^2 (inf: none); None: none has one.
    s_max_mva: np.ndarray | None = None
    # K, the price-quantity steps a participant generator's offer may have (the market's
    # step offers, ``GeneratorOffers.seg_mw``): each step a variable of its own in [0, its
    # MW] at its price, P the sum of the steps taken where an offer has steps. 0: quadratic
    # offers only, and the model is laid out as without steps.
    bid_segments: int = 0

    @property
    def n(self) -> int:
        return int(self.bus.size)

    @property
    def bidding(self) -> np.ndarray:
        """The generators that are market participants (their indices)."""
        return np.zeros(0, int) if self.bid is None else np.flatnonzero(self.bid >= 0)


@dataclass(frozen=True)
class PiecewiseCosts:
    """Piecewise-linear costs, as MATPOWER's constrained cost variables: each term is a
    convex cost max_s (slope_s X + intercept_s) ($/h) of one generator's X = P (MW) or Q
    (Mvar); the solver adds a variable y >= every segment's line and pays y."""

    gen: np.ndarray  # (n_terms,) generator index of each term
    reactive: np.ndarray  # (n_terms,) bool: the term prices Q, not P
    term: np.ndarray  # (n_segments,) term of each segment
    slope: np.ndarray  # (n_segments,) $/MWh ($/Mvarh)
    intercept: np.ndarray  # (n_segments,) $/h

    @property
    def n(self) -> int:
        return int(self.gen.size)


@dataclass(frozen=True)
class Loads:
    """Stochastic demand D_S: nominal (peak) values; profiles scale them in time."""

    ids: tuple[str, ...]
    bus: np.ndarray
    p_mw: np.ndarray
    q_mvar: np.ndarray

    @property
    def n(self) -> int:
        return int(self.bus.size)


@dataclass(frozen=True)
class Solar:
    """Stochastic generators G_S (PV): not dispatchable, forecast in the profiles."""

    ids: tuple[str, ...]
    bus: np.ndarray
    p_max_mw: np.ndarray

    @property
    def n(self) -> int:
        return int(self.bus.size)


@dataclass(frozen=True)
class ControllableDemand:
    """Controllable demand D_C: each participant can give up part of a load's demand.

    Virtual generation P_VG = P_DC_hat - P_DC with 0 <= P_VG <= vg_max_fraction * P_DS_hat of
    its load; Q_VG = tan_phi * P_VG (the load's power factor). With ``segments`` = K > 0 each
    participant also has K steps s_j in [0, MW_j] at prices c_j: its virtual generation is
    P_VG + sum_j s_j, its cost A P_VG^2 + B P_VG + C + sum_j c_j s_j (a step bid sets
    A = B = C = 0 and P_VG's bound to 0; a quadratic bid every MW_j to 0).
    """

    ids: tuple[str, ...]
    load: np.ndarray  # index into Loads
    bus: np.ndarray
    vg_max_fraction: np.ndarray
    tan_phi: np.ndarray
    # Price-quantity steps a participant's bid may have (the market's step bids): each step
    # is a variable of its own in [0, its MW] at its price. 0: quadratic bids only, and the
    # model is the paper's.
    segments: int = 0

    @property
    def n(self) -> int:
        return int(self.bus.size)


@dataclass(frozen=True)
class Storage:
    """Batteries (the market's storage participants), one state of charge each:
    soc[k+1] = soc[k] + dT (eta_c P_ch - P_dis / eta_d), soc within [soc_min, soc_max], P_ch
    and P_dis within [0, their ratings] and never both at once (P_ch P_dis <= a tolerance),
    Q within +- S where it has an inverter rating S ((P_dis - P_ch)^2 + Q^2 <= S^2), else 0.
    A measured state of charge outside [soc_min, soc_max] never makes a solve infeasible:
    the limits are widened to what the battery can reach from it (``soc_bounds_mwh`` in
    ``solver/formulation.py``)."""

    bus: np.ndarray
    soc_min_mwh: np.ndarray
    soc_max_mwh: np.ndarray
    charge_mw: np.ndarray
    discharge_mw: np.ndarray
    charge_efficiency: np.ndarray  # (0, 1]
    discharge_efficiency: np.ndarray  # (0, 1]
    s_max_mva: np.ndarray  # inf: no rating (and no reactive power)

    @property
    def n(self) -> int:
        return int(self.bus.size)


@dataclass(frozen=True)
class Network:
    name: str
    base_mva: float
    ref_bus: int  # index of the reference (slack) bus
    buses: Buses
    branches: Branches
    gens: Generators
    loads: Loads
    solar: Solar
    demand: ControllableDemand
    source: str = field(default="", compare=False)
    # Every reference bus (MATPOWER: one per island, each held at its own angle); None = ref_bus.
    ref_buses: np.ndarray | None = field(default=None, compare=False)
    notes: tuple[str, ...] = field(default=(), compare=False)  # what the reader did not model
    storage: Storage | None = None  # the market's batteries (None: none)

    @property
    def n_bus(self) -> int:
        return self.buses.n

    @property
    def refs(self) -> np.ndarray:
        """Indices of the reference buses (``ref_bus`` first)."""
        if self.ref_buses is None:
            return np.array([self.ref_bus], dtype=int)
        return np.asarray(self.ref_buses, dtype=int)

    def ref_angles_deg(self) -> np.ndarray:
        """The angle each reference bus is held at (its case angle; 0 without one)."""
        va = self.buses.va_deg
        return np.zeros(self.refs.size) if va is None else np.asarray(va, float)[self.refs]

    def bus_index(self, bus_id: int) -> int:
        hits = np.flatnonzero(self.buses.ids == bus_id)
        if hits.size == 0:
            raise KeyError(f"no bus {bus_id} in {self.name}")
        return int(hits[0])

    def areas(self) -> dict[int, np.ndarray]:
        """Area number -> indices of its buses, in area order."""
        return {int(a): np.flatnonzero(self.buses.area == a) for a in np.unique(self.buses.area)}

    def with_bid_generators(self, bus: np.ndarray, q_min_mvar: np.ndarray,
                            q_max_mvar: np.ndarray, s_max_mva: np.ndarray,
                            ramp_mw_per_h: np.ndarray, segments: int = 0) -> Network:
        """The network with a dispatchable generator appended for each market participant
        that is one (ids ``B0``, ``B1``, ...; ``bus``: bus indices): its P limits and its
        cost come with each run's offers (``EmpcInputs.gen_offers``, column j for the j-th),
        its Q limits, inverter rating (inf: none) and ramp limit (inf: none) are its own.
        ``segments`` = K > 0: an offer may also be up to K price-quantity steps
        (``GeneratorOffers.seg_mw``, ``seg_price_usd_per_mwh``; ``Generators.bid_segments``)."""
        from dataclasses import replace

        g, m = self.gens, len(bus)
        if segments < 0:
            raise ValueError(f"segments = {segments}: a count of steps, >= 0")
        if m == 0:
            return self

        def cat(a: np.ndarray, b: np.ndarray | float) -> np.ndarray:
            return np.r_[a, np.broadcast_to(np.asarray(b, a.dtype if a.size else float), m)]

        ramp = np.asarray(ramp_mw_per_h, float)
        q_cost = None if g.qc2 is None else (cat(g.qc2, 0.0), cat(g.qc1, 0.0), cat(g.qc0, 0.0))
        return replace(self, gens=replace(
            g, ids=(*g.ids, *(f"B{j}" for j in range(m))), bus=cat(g.bus, np.asarray(bus)),
            pmin_mw=cat(g.pmin_mw, 0.0), pmax_mw=cat(g.pmax_mw, 0.0),
            qmin_mvar=cat(g.qmin_mvar, np.asarray(q_min_mvar, float)),
            qmax_mvar=cat(g.qmax_mvar, np.asarray(q_max_mvar, float)),
            c2=cat(g.c2, 0.0), c1=cat(g.c1, 0.0), c0=cat(g.c0, 0.0),
            ramp_down_mw_per_h=cat(g.ramp_down_mw_per_h, -ramp),
            ramp_up_mw_per_h=cat(g.ramp_up_mw_per_h, ramp),
            price_following=cat(g.price_following, False),
            qc2=None if q_cost is None else q_cost[0], qc1=None if q_cost is None else q_cost[1],
            qc0=None if q_cost is None else q_cost[2],
            bid=np.r_[np.full(g.n, -1) if g.bid is None else g.bid, np.arange(m)],
            s_max_mva=np.r_[np.full(g.n, np.inf) if g.s_max_mva is None else g.s_max_mva,
                            np.asarray(s_max_mva, float)],
            bid_segments=int(segments)))

    def with_areas(self, area: np.ndarray) -> Network:
        """The same network with another area map (one entry per bus)."""
        from dataclasses import replace

        area = np.asarray(area, dtype=int)
        if area.shape != (self.n_bus,):
            raise CaseError(f"area map has {area.size} entries for {self.n_bus} buses")
        return replace(self, buses=replace(self.buses, area=area))


def branch_admittances(br: Branches, base_mva: float = 1.0) -> tuple[np.ndarray, ...]:
    """Per-branch Yff, Yft, Ytf, Ytt (complex p.u.), MATPOWER's makeYbus convention."""
    ys = 1.0 / (br.r_pu + 1j * br.x_pu)
    tap = br.tap * np.exp(1j * np.deg2rad(br.shift_deg))
    ytt = ys + 1j * br.b_pu / 2
    yff = ytt / (tap * np.conj(tap))
    yft = -ys / np.conj(tap)
    ytf = -ys / tap
    return yff, yft, ytf, ytt


def make_ybus(net: Network) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
    """Ybus, Yf, Yt (sparse complex), as MATPOWER's makeYbus."""
    n, br = net.n_bus, net.branches
    yff, yft, ytf, ytt = branch_admittances(br)
    rows = np.arange(br.n)
    yf = sp.csr_matrix(
        (np.r_[yff, yft], (np.r_[rows, rows], np.r_[br.f, br.t])), shape=(br.n, n)
    )
    yt = sp.csr_matrix(
        (np.r_[ytf, ytt], (np.r_[rows, rows], np.r_[br.f, br.t])), shape=(br.n, n)
    )
    cf = sp.csr_matrix((np.ones(br.n), (rows, br.f)), shape=(br.n, n))
    ct = sp.csr_matrix((np.ones(br.n), (rows, br.t)), shape=(br.n, n))
    ysh = (net.buses.gs_mw + 1j * net.buses.bs_mvar) / net.base_mva
    ybus = cf.T @ yf + ct.T @ yt + sp.diags(ysh)
    return sp.csr_matrix(ybus), yf, yt


def validate(net: Network, where: str) -> None:
    """Structural checks every loader runs; raises CaseError naming ``where``."""
    b, br = net.buses, net.branches
    if b.n == 0:
        raise CaseError(f"{where}: the case has no buses")
    if not 0 <= net.ref_bus < b.n or not np.all((net.refs >= 0) & (net.refs < b.n)):
        raise CaseError(f"{where}: no reference bus")
    for name, arr, limit in (
        ("branch r", br.r_pu, False),
        ("branch x", br.x_pu, False),
        ("branch b", br.b_pu, False),
        ("bus vmin", b.vmin_pu, True),  # limits may be +-Inf: no limit (MATPOWER)
        ("bus vmax", b.vmax_pu, True),
        ("gen pmax", net.gens.pmax_mw, True),
        ("gen pmin", net.gens.pmin_mw, True),
        ("load p", net.loads.p_mw, False),
        ("load q", net.loads.q_mvar, False),
    ):
        bad = np.flatnonzero(np.isnan(arr) if limit else ~np.isfinite(arr))
        if bad.size:
            what = "a number" if limit else "a finite number"
            raise CaseError(f"{where}: {name} of element {bad[0] + 1} is not {what}")
    zero = np.flatnonzero((br.r_pu == 0) & (br.x_pu == 0))
    if zero.size:
        k = zero[0]
        raise CaseError(
            f"{where}: branch {k + 1} ({b.ids[br.f[k]]}-{b.ids[br.t[k]]}) has zero impedance"
        )
    bad_v = np.flatnonzero(b.vmin_pu > b.vmax_pu)
    if bad_v.size:
        raise CaseError(f"{where}: bus {b.ids[bad_v[0]]} has vmin > vmax")
    bad_g = np.flatnonzero(net.gens.pmin_mw > net.gens.pmax_mw)
    if bad_g.size:
        raise CaseError(f"{where}: generator {net.gens.ids[bad_g[0]]} has pmin > pmax")
    islands = islanded_buses(net)
    if islands.size:
        ids = ", ".join(str(i) for i in b.ids[islands[:10]])
        more = f" and {islands.size - 10} more" if islands.size > 10 else ""
        which = "the reference bus" if net.refs.size == 1 else "any reference bus"
        raise CaseError(
            f"{where}: buses not connected to {which}: {ids}{more} (every island needs a "
            "reference bus)"
        )


def bus_adjacency(net: Network) -> sp.csr_matrix:
    """The bus graph's symmetric 0/1 adjacency (parallel branches counted once)."""
    n, br = net.n_bus, net.branches
    adj = sp.coo_matrix((np.ones(br.n), (br.f, br.t)), shape=(n, n)).tocsr()
    return ((adj + adj.T) > 0).astype(float)


def islanded_buses(net: Network) -> np.ndarray:
    """Indices of buses with no path to a reference bus."""
    from scipy.sparse.csgraph import connected_components

    _, label = connected_components(bus_adjacency(net), directed=False)
    return np.flatnonzero(~np.isin(label, label[net.refs]))


def branch_flows(
    net: Network, vm_pu: np.ndarray, va_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Branch flows (MW, Mvar) at the from and to ends for bus voltages (last axis = bus)."""
    br = net.branches
    v = vm_pu * np.exp(1j * np.deg2rad(va_deg))
    yff, yft, ytf, ytt = branch_admittances(br)
    vf, vt = v[..., br.f], v[..., br.t]
    sf = vf * np.conj(yff * vf + yft * vt) * net.base_mva
    st = vt * np.conj(ytf * vf + ytt * vt) * net.base_mva
    return sf.real, sf.imag, st.real, st.imag


def graph_areas(net: Network, k: int) -> np.ndarray:
    """A k-way split of the bus graph into connected, balanced control areas (1..k).

    Recursive spectral bisection: the largest area is cut at the median of the Fiedler
    vector of its (unweighted) graph Laplacian; buses a cut leaves disconnected join the
    neighbouring area they touch most. For cases whose ``BUS_AREA`` is a single area.
    """
    from scipy.sparse.csgraph import connected_components, laplacian

    n = net.n_bus
    if not 2 <= k <= n:
        raise CaseError(f"{net.name}: cannot split {n} buses into {k} areas")
    adj = bus_adjacency(net)
    area = np.zeros(n, dtype=int)
    for new in range(1, k):
        sizes = np.bincount(area, minlength=new)
        big = int(np.argmax(sizes))
        idx = np.flatnonzero(area == big)
        sub = adj[idx][:, idx]
        lap = laplacian(sub).toarray()
        _, vecs = np.linalg.eigh(lap)
        fiedler = vecs[:, 1]
        order = np.argsort(fiedler, kind="stable")
        half = order[idx.size // 2 :]
        area[idx[half]] = new
        # Keep both halves connected: stray components join their best-connected neighbour.
        for part in (big, new):
            members = np.flatnonzero(area == part)
            _, label = connected_components(adj[members][:, members], directed=False)
            keep = np.argmax(np.bincount(label))
            for comp in np.unique(label):
                if comp == keep:
                    continue
                stray = members[label == comp]
                touch = adj[stray].tocoo()
                neigh = area[touch.col]
                neigh = neigh[neigh != part]
                area[stray] = np.bincount(neigh).argmax() if neigh.size else part
    return area + 1


def random_areas(net: Network, k: int, seed: int) -> np.ndarray:
    """A seeded random k-way split of the bus graph into connected control areas (1..k),
    unbalanced by design: k seed buses drawn at random, then one bus at a time joins the
    area of a random edge leaving the areas grown so far (an area with a long border grows
    faster, so sizes spread widely). Every area is connected; with a connected bus graph
    every bus gets an area. For testing the distributed solve on any partition."""
    n = net.n_bus
    if not 2 <= k <= n:
        raise CaseError(f"{net.name}: cannot split {n} buses into {k} areas")
    rng = np.random.default_rng(seed)
    adj = bus_adjacency(net)
    area = np.zeros(n, dtype=int)
    seeds = rng.choice(n, size=k, replace=False)
    area[seeds] = np.arange(1, k + 1)
    edges = [(int(s), int(v)) for s in seeds for v in adj.indices[adj.indptr[s]:adj.indptr[s + 1]]]
    while edges:
        j = int(rng.integers(len(edges)))
        edges[j], edges[-1] = edges[-1], edges[j]
        u, v = edges.pop()
        if area[v]:
            continue
        area[v] = area[u]
        edges.extend((v, w) for w in adj.indices[adj.indptr[v]:adj.indptr[v + 1]] if not area[w])
    if not area.all():
        raise CaseError(f"{net.name}: the bus graph is not connected "
                        f"({int((area == 0).sum())} buses unreachable from the areas' seeds)")
    return area
