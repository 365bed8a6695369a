"""The feeder as the dashboard draws it: every bus placed by its topology (``app.layout``)
with its control area, nominal load and PV capacity; the branches with the tie lines between
areas marked; and the enabled participants the asking client may see (the operator sees
every one, a participant only itself)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from app.auth import Principal
from app.feeder import Feeder
from app.layout import one_line
from app.market.participants import active
from app.models import Participant


def _per_bus(ids: Any, bus: Any, values: Any) -> dict[int, float]:
    """The sum of ``values`` at each bus number (``bus``: indices into ``ids``)."""
    out: dict[int, float] = {}
    for i, v in zip(bus, values, strict=True):
        out[int(ids[i])] = out.get(int(ids[i]), 0.0) + float(v)
    return out


def visible(db: Session, feeder: Feeder, who: Principal) -> list[Participant]:
    """The enabled participants ``who`` may see on the diagram: all for the operator, else
    the participant itself."""
    return [p for p in active(db, feeder) if who.is_operator or p.id == who.participant_id]


def feeder_diagram(db: Session, feeder: Feeder, who: Principal) -> dict[str, Any]:
    """The one-line diagram's data (the fields of ``GET /v1/feeder``)."""
    net = feeder.net
    ids = net.buses.ids
    area = {int(b): int(a) for b, a in zip(ids, net.buses.area, strict=True)}
    load = _per_bus(ids, net.loads.bus, net.loads.p_mw)
    pv = _per_bus(ids, net.solar.bus, net.solar.p_max_mw)
    refs = {int(ids[i]) for i in net.refs}
    return {
        "feeder_id": feeder.id, "base_mva": net.base_mva, "areas": sorted(set(area.values())),
        "buses": [{"bus": p.bus, "area": area[p.bus], "x": p.x, "y": p.y, "parent": p.parent,
                   "substation": p.bus in refs, "load_mw": load.get(p.bus, 0.0),
                   "pv_mw": pv.get(p.bus, 0.0)} for p in one_line(net)],
        "branches": [{"from_bus": int(ids[f]), "to_bus": int(ids[t]),
                      "tie_line": area[int(ids[f])] != area[int(ids[t])]}
                     for f, t in zip(net.branches.f, net.branches.t, strict=True)],
        "participants": [{"participant_id": p.id, "name": p.name, "bus": p.bus}
                         for p in visible(db, feeder, who)],
    }
