"""Isolated buses and out-of-service elements are left out as MATPOWER's ``ext2int`` does,
and the results keep the case's numbering: against PYPOWER's ``runopf`` on the same case."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import write_case
from pypower.api import case30, ppoption, runopf

from solver.cases import load_case
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, window


def _matpower_text(ppc: dict) -> str:
    """A MATPOWER version-2 file of a PYPOWER case dict (plain matrices)."""
    out = ["function mpc = edited", "mpc.version = '2';", f"mpc.baseMVA = {ppc['baseMVA']!r};"]
    for name in ("bus", "gen", "branch", "gencost"):
        rows = ["\t" + "\t".join(repr(float(v)) for v in row) + ";" for row in ppc[name]]
        out += [f"mpc.{name} = [", *rows, "];"]
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def edited(tmp_path_factory):
    """case30 with bus 26 isolated (type 4: its load, its branch 25-26 go), generator 5
    (bus 23) out of service and branch 10-17 out of service."""
    ppc = case30()
    ppc["bus"][25, 1] = 4
    ppc["gen"][4, 7] = 0
    k = int(np.flatnonzero((ppc["branch"][:, 0] == 10) & (ppc["branch"][:, 1] == 17))[0])
    ppc["branch"][k, 10] = 0
    path = write_case(tmp_path_factory.mktemp("ext2int"), _matpower_text(ppc), ".m", "edited")
    tight = {f"PDIPM_{k}TOL": 1e-10 for k in ("FEAS", "GRAD", "COMP", "COST")}
    ref = runopf(ppc, ppoption(VERBOSE=0, OUT_ALL=0, **tight))
    assert ref["success"]
    return load_case(path), ref, k


def test_left_out_as_ext2int(edited):
    net, _, k = edited
    assert 26 not in net.buses.ids and net.n_bus == 29
    assert "bus26" not in net.loads.ids
    assert net.gens.ids == ("gen1", "gen2", "gen3", "gen4", "gen6")  # rows of mpc.gen
    ends = {(int(net.buses.ids[f]), int(net.buses.ids[t]))
            for f, t in zip(net.branches.f, net.branches.t, strict=True)}
    assert (10, 17) not in ends and (25, 26) not in ends
    assert net.branches.n == 41 - 2


def test_solves_as_pypower_with_the_case_numbering(edited):
    net, ref, _ = edited
    inp = window(net, constant_profiles(net, 1), 0, 1)
    res = CentralizedSolver(net, 1, inp.dt_h).solve(inp)
    assert res.status == "optimal"
    assert res.objective == pytest.approx(ref["f"], rel=1e-6)
    # PYPOWER's result is back in the case's numbering (int2ext): match by bus number.
    bus = ref["bus"]
    row = {int(b): i for i, b in enumerate(bus[:, 0])}
    at = [row[int(b)] for b in net.buses.ids]
    np.testing.assert_allclose(res.lmp_usd_per_mwh[0], bus[at, 13], atol=1e-3)
    np.testing.assert_allclose(res.vm_pu[0], bus[at, 7], atol=1e-4)
    on = ref["gen"][:, 7] > 0
    np.testing.assert_allclose(res.pg_mw[0], ref["gen"][on, 1], atol=1e-3)
