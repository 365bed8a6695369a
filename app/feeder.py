"""The deployment's feeder: the network (without the case's controllable demand, which the
participants replace), its shipped profiles (the defaults where nothing was posted) and its
local time zone."""

from __future__ import annotations

from dataclasses import dataclass, replace
from datetime import datetime
from functools import cached_property
from zoneinfo import ZoneInfo

import numpy as np

from solver.cases import load_case_with_day
from solver.inputs import Profiles
from solver.network import ControllableDemand, Network, graph_areas


@dataclass(frozen=True)
class BusPeaks:
    """Each bus's largest load P, |Q| and PV rating in the feeder's data (the case's values
    and its shipped profiles), case bus number -> MW / Mvar; buses without one are absent."""

    load_p_mw: dict[int, float]
    load_q_mvar: dict[int, float]
    pv_p_mw: dict[int, float]


@dataclass(frozen=True)
class Feeder:
    id: str
    net: Network  # demand: none (the market's participants are added per run)
    profiles: Profiles | None  # the shipped day, or None (a MATPOWER case)
    tz: ZoneInfo

    @property
    def load_buses(self) -> list[int]:
        """Case numbers of the buses with load (participants may register there)."""
        b = self.net.buses.ids
        return sorted({int(b[i]) for i, p in zip(self.net.loads.bus, self.net.loads.p_mw,
                                                  strict=True) if p > 0})

    @property
    def solar_buses(self) -> list[int]:
        return sorted({int(self.net.buses.ids[i]) for i in self.net.solar.bus})

    @property
    def bus_ids(self) -> list[int]:
        return [int(i) for i in self.net.buses.ids]

    @cached_property
    def peaks(self) -> BusPeaks:
        net, prof = self.net, self.profiles
        load_p, load_q, pv = {}, {}, {}
        for bus in self.bus_ids:
            at, sol = self.loads_at(bus), self.solar_at(bus)
            if at.size:
                p, q = [abs(net.loads.p_mw[at].sum())], [abs(net.loads.q_mvar[at].sum())]
                if prof is not None:
                    p.append(float(np.abs(prof.load_p_mw[:, at].sum(axis=1)).max()))
                    q.append(float(np.abs(prof.load_q_mvar[:, at].sum(axis=1)).max()))
                load_p[bus], load_q[bus] = float(max(p)), float(max(q))
            if sol.size:
                v = [float(net.solar.p_max_mw[sol].sum())]
                if prof is not None:
                    v.append(float(prof.solar_p_mw[:, sol].sum(axis=1).max()))
                pv[bus] = max(v)
        return BusPeaks(load_p, load_q, pv)

    @cached_property
    def peak_load_mw(self) -> float:
        """The feeder's largest total load P: its case's nominal total, or the largest
        interval's total in its shipped profiles, whichever is larger (MW)."""
        total = [float(self.net.loads.p_mw.sum())]
        if self.profiles is not None:
            total.append(float(self.profiles.load_p_mw.sum(axis=1).max()))
        return max(total)

    @property
    def substation_buses(self) -> list[int]:
        """Case numbers of the reference buses (the substation: no participant device)."""
        return sorted(int(self.net.buses.ids[i]) for i in self.net.refs)

    def loads_at(self, bus: int) -> np.ndarray:
        return np.flatnonzero(self.net.loads.bus == self.net.bus_index(bus))

    def solar_at(self, bus: int) -> np.ndarray:
        return np.flatnonzero(self.net.solar.bus == self.net.bus_index(bus))

    def profile_row(self, t: datetime) -> int | None:
        """The shipped profile's interval at t's local time of day (None without profiles)."""
        if self.profiles is None:
            return None
        local = t.astimezone(self.tz)
        minutes = local.hour * 60 + local.minute
        return int(minutes // self.profiles.step_minutes) % self.profiles.n

    def with_participants(self, buses: list[int], steps: int = 0) -> Network:
        """The network whose controllable demand is one resource per participant (in order)
        at these buses; each takes the power factor of its bus's load, and may bid ``steps``
        price-quantity steps (0: quadratic bids only)."""
        net = self.net
        idx = [net.bus_index(b) for b in buses]
        load = []
        tan_phi = []
        for bi in idx:
            at = np.flatnonzero(net.loads.bus == bi)
            p, q = net.loads.p_mw[at].sum(), net.loads.q_mvar[at].sum()
            load.append(int(at[0]))
            tan_phi.append(q / p if p != 0 else 0.0)
        n = len(buses)
        demand = ControllableDemand(
            ids=tuple(f"P{k}" for k in range(n)), load=np.array(load, dtype=int),
            bus=np.array(idx, dtype=int), vg_max_fraction=np.ones(n),
            tan_phi=np.array(tan_phi, dtype=float), segments=steps,
        )
        return replace(net, demand=demand)


def load_feeder(spec: str, tz: str) -> Feeder:
    """Read the feeder ``spec`` (a shipped name or a .m / .json file); CaseError if bad.

    For a MATPOWER case the generators at the reference bus are the substation import:
    their linear cost follows the wholesale price (the others keep their MATPOWER costs)."""
    net, profiles = load_case_with_day(spec)
    if not net.gens.price_following.any():
        g = net.gens
        follows = np.isin(g.bus, net.refs)
        if g.pwl is not None:  # a piecewise-linear cost is not a price-following one
            follows &= ~np.isin(np.arange(g.n), g.pwl.gen)
        net = replace(net, gens=replace(g, price_following=follows))
    if np.unique(net.buses.area).size < 2 and net.n_bus >= 2:
        # ALADIN needs control areas: a case with one splits into two of its bus graph.
        net = net.with_areas(graph_areas(net, 2))
    empty = ControllableDemand(ids=(), load=np.zeros(0, int), bus=np.zeros(0, int),
                               vg_max_fraction=np.zeros(0), tan_phi=np.zeros(0))
    return Feeder(id=net.name, net=replace(net, demand=empty), profiles=profiles,
                  tz=ZoneInfo(tz))
