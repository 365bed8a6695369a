"""Convert the stand-in feeder (``feeder.json``: a balanced 13-bus stand-in for Lebanon, NH
derived from the IEEE 13-node test feeder; not part of this repository) to the project's
case format, adding the market data the source file leaves out (documented in
``lebanon13/README.md``). Run once; the output ``lebanon13/lebanon13.json`` is committed, so
the project never needs the source file at run time.

    python solver/data/convert_lebanon13.py PATH/TO/feeder.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# Market data not in the feeder file (defaults documented in lebanon13/README.md).
IMPORT = {
    "id": "SUB",
    "pmin_mw": -3.0,  # reverse flow up to 3 MW (the PV and virtual generation stay far below)
    "pmax_mw": 10.0,
    "qmin_mvar": -6.0,
    "qmax_mvar": 6.0,
    "c2": 0.5,  # $/MW^2h: a small convex term, the import's price impact
    "c1": 40.0,  # $/MWh placeholder; price_following replaces it by the wholesale price
    "c0": 0.0,
    "ramp_up_mw_per_h": 6.0,  # 0.5 MW per 5-minute interval
    "ramp_down_mw_per_h": 6.0,
    "price_following": True,
}
ENERGY_MAX_PU_H = 0.0002  # 1 kWh at each non-substation bus; x_min = 0
VG_MAX_FRACTION = 0.2  # the paper: flexible demand up to 20% of the bus's demand


def convert(feeder: dict) -> dict:
    shunts = {s["bus"]: s["q_mvar_at_1pu"] for s in feeder["shunt_capacitors"]}
    sub = feeder["substation_bus"]
    buses = [
        {
            "id": b["id"],
            "name": f"IEEE {b['ieee_name']}",
            "area": b["area"],
            "type": "ref" if b["id"] == sub else "pq",
            "vmin_pu": b["vmin_pu"],
            "vmax_pu": b["vmax_pu"],
            "bs_mvar": shunts.get(b["id"], 0.0),
            "base_kv": b["vn_kv"],
            "energy_min_pu_h": 0.0,
            "energy_max_pu_h": 0.0 if b["id"] == sub else ENERGY_MAX_PU_H,
        }
        for b in feeder["buses"]
    ]
    branches = [
        {
            "from": br["from"],
            "to": br["to"],
            "name": f"{br['kind']} {br['ieee_config']}",
            "r_pu": br["r_pu"],
            "x_pu": br["x_pu"],
            "b_pu": br["b_pu"],
            "rate_a_mva": br["rate_a_mva"],
        }
        for br in feeder["branches"]
    ]
    loads = [
        {"id": f"L{k + 1}", "bus": ld["bus"], "p_mw": ld["p_mw"], "q_mvar": ld["q_mvar"]}
        for k, ld in enumerate(feeder["peak_loads"])
    ]
    solar = [
        {"id": f"PV{k + 1}", "bus": pv["bus"], "p_max_mw": pv["p_max_mw"]}
        for k, pv in enumerate(feeder["solar_pv"])
    ]
    demand = [
        {"id": f"DC{k + 1}", "load": ld["id"], "vg_max_fraction": VG_MAX_FRACTION}
        for k, ld in enumerate(loads)
    ]
    return {
        "format": "dempc-case",
        "version": 1,
        "name": feeder["name"],
        "description": feeder["description"],
        "base_mva": feeder["base_mva"],
        "buses": buses,
        "branches": branches,
        "generators": [{**IMPORT, "bus": sub}],
        "loads": loads,
        "solar": solar,
        "controllable_demand": demand,
        "profiles": "profiles_2026-07-15.csv",
    }


def main() -> None:
    src = Path(sys.argv[1])
    out = Path(__file__).parent / "lebanon13" / "lebanon13.json"
    out.write_text(json.dumps(convert(json.loads(src.read_text())), indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
