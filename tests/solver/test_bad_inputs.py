"""Bad case files: one clear message naming the file and the line (MATPOWER) or field (JSON),
exit code 2, no traceback; and property tests that the loaders only ever raise CaseError."""

from __future__ import annotations

import copy
import json
import math
import re

import numpy as np
import pytest
from conftest import LEBANON13_JSON, matpower_path, run_cli, write_case
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver.cases import parse_case_json, parse_matpower
from solver.network import CaseError, islanded_buses, validate

CASE9 = matpower_path("case9").read_text()


def _lines() -> list[str]:
    return CASE9.splitlines()


def _find(lines: list[str], *tokens: str, after: str | None = None) -> int:
    """Index of the first line whose leading whitespace tokens are ``tokens``
    (optionally only after the line starting the matrix ``after``, e.g. 'mpc.gen')."""
    start = 0
    if after is not None:
        start = next(i for i, ln in enumerate(lines) if ln.startswith(after + " "))
    for i in range(start, len(lines)):
        if lines[i].split()[: len(tokens)] == list(tokens):
            return i
    raise AssertionError(f"no line starting {tokens}")


def _set_tokens(line: str, changes: dict[int, str]) -> str:
    body = line.strip().rstrip(";").split()
    for col, val in changes.items():
        body[col] = val
    return "\t" + "\t".join(body) + ";"


def _edit(where: str, tokens: tuple[str, ...], changes: dict[int, str]) -> tuple[str, int]:
    """case9 with one matrix row edited; returns (text, 1-based line number)."""
    lines = _lines()
    i = _find(lines, *tokens, after=where)
    lines[i] = _set_tokens(lines[i], changes)
    return "\n".join(lines) + "\n", i + 1


def _run_bad(tmp_path, text: str, suffix: str, stem: str):
    path = write_case(tmp_path, text, suffix, stem)
    proc = run_cli("solve", path, "-T", "1")
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    msg = proc.stderr.strip()
    assert msg.count("\n") == 0, msg  # one message
    assert msg.startswith("dempc: ")
    assert str(path) in msg
    return path, msg


# ----------------------------------------------------------------------------- MATPOWER

LINE_CASES = {
    # name: (matrix, leading tokens of the row, {column: new value}, words in the message)
    "unknown bus in gen": ("mpc.gen", ("1", "72.3"), {0: "99"}, ["unknown bus 99", "generator"]),
    "unknown bus in branch (to)": ("mpc.branch", ("5", "6"), {1: "42"}, ["unknown bus 42"]),
    "unknown bus in branch (from)": ("mpc.branch", ("9", "4"), {0: "77"}, ["unknown bus 77"]),
    "NaN value": ("mpc.bus", ("5", "1", "90"), {2: "NaN"}, ["NaN"]),
    "not a number": ("mpc.bus", ("7", "1"), {3: "3O"}, ["not a number", "3O"]),
    "zero impedance": ("mpc.branch", ("4", "5"), {2: "0", 3: "0"}, ["zero impedance"]),
    "duplicate bus": ("mpc.bus", ("6", "1"), {0: "4"}, ["bus 4 appears twice"]),
}


@pytest.mark.parametrize("name", sorted(LINE_CASES))
def test_matpower_error_names_file_and_line(tmp_path, name):
    where, tokens, changes, words = LINE_CASES[name]
    text, lineno = _edit(where, tokens, changes)
    path, msg = _run_bad(tmp_path, text, ".m", "bad")
    assert f"{path}:{lineno}:" in msg
    for w in words:
        assert w in msg


def test_matpower_wrong_column_count(tmp_path):
    lines = _lines()
    i = _find(lines, "7", "1", after="mpc.bus")
    lines[i] = "\t" + "\t".join(lines[i].strip().rstrip(";").split()[:-1]) + ";"
    path, msg = _run_bad(tmp_path, "\n".join(lines), ".m", "cols")
    assert f"{path}:{i + 1}:" in msg
    assert "12 columns" in msg and "13" in msg


def test_matpower_too_few_columns(tmp_path):
    lines = _lines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("mpc.branch "))
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("]"))
    for i in range(start + 1, end):
        lines[i] = "\t" + "\t".join(lines[i].strip().rstrip(";").split()[:9]) + ";"
    path, msg = _run_bad(tmp_path, "\n".join(lines), ".m", "narrow")
    assert f"{path}:{start + 2}:" in msg and "at least 11" in msg


def test_matpower_no_reference_bus(tmp_path):
    text, _ = _edit("mpc.bus", ("1", "3"), {1: "2"})
    _, msg = _run_bad(tmp_path, text, ".m", "noref")
    assert "no reference bus" in msg


def test_matpower_islanded_buses(tmp_path):
    lines = _lines()
    del lines[_find(lines, "3", "6", after="mpc.branch")]  # bus 3 (with a generator) cut off
    _, msg = _run_bad(tmp_path, "\n".join(lines), ".m", "island")
    assert "not connected to the reference bus: 3" in msg


def test_matpower_piecewise_linear_breakpoints_must_increase(tmp_path):
    lines = _lines()
    i = _find(lines, "2", "1500", after="mpc.gencost")
    for k in range(3):
        lines[i + k] = "\t1\t0\t0\t2\t250\t0\t250\t2500;"
    path, msg = _run_bad(tmp_path, "\n".join(lines), ".m", "pwl")
    assert f"{path}:{i + 1}:" in msg
    assert "breakpoints must increase" in msg


def test_matpower_unclosed_matrix(tmp_path):
    lines = _lines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("mpc.gencost "))
    text = "\n".join(lines[: start + 3])  # the matrix never ends
    _, msg = _run_bad(tmp_path, text, ".m", "open")
    assert "mpc.gencost" in msg and "not closed" in msg


def test_missing_file_and_unknown_format(tmp_path):
    proc = run_cli("solve", tmp_path / "nothere.m")
    assert proc.returncode == 2 and "nothere.m: no such file" in proc.stderr
    path = write_case(tmp_path, "x", ".txt")
    proc = run_cli("solve", path)
    assert proc.returncode == 2 and str(path) in proc.stderr and "format" in proc.stderr
    assert "Traceback" not in proc.stderr


# Bugs found while writing this suite (see the report): these inputs are bad input, so the
# CLI should exit 2 naming the file and line, but today it does not.
INF_CASES = {
    # OverflowError: int(inf) in the bus lookup / cost-model parsing -> traceback.
    "gen bus Inf": ("mpc.gen", ("1", "72.3"), {0: "Inf"}),
    "branch from Inf": ("mpc.branch", ("1", "4"), {0: "Inf"}),
    "gencost NCOST Inf": ("mpc.gencost", ("2", "1500"), {3: "Inf"}),
    # Accepted by the loader, then IPOPT fails (exit 1, Invalid_Number_Detected).
    "gencost c1 Inf": ("mpc.gencost", ("2", "1500"), {5: "Inf"}),
    "bus Gs Inf": ("mpc.bus", ("5", "1", "90"), {4: "Inf"}),
}


@pytest.mark.parametrize("name", sorted(INF_CASES))
def test_matpower_non_finite_numbers_are_bad_input(tmp_path, name):
    where, tokens, changes = INF_CASES[name]
    text, lineno = _edit(where, tokens, changes)
    path, msg = _run_bad(tmp_path, text, ".m", "inf")
    assert f"{path}:{lineno}:" in msg


def test_matpower_infinite_base_mva_is_bad_input(tmp_path):
    text = CASE9.replace("mpc.baseMVA = 100;", "mpc.baseMVA = Inf;")
    assert text != CASE9
    _, msg = _run_bad(tmp_path, text, ".m", "infbase")
    assert "baseMVA" in msg



@pytest.mark.parametrize(("dcline", "count"), [
    ("[1 2 1 10 10 0 0 1 1 0 100 -10 10 -10 10 0 0; 2 3 1 10 10 0 0 1 1 0 100 -10 10 -10 10 0 0]",
     " (2 DC lines)"),
    ("{1, 2}", ""),  # not a matrix (was a TypeError): still only a note
])
def test_matpower_dcline_is_a_note_whatever_it_holds(dcline, count):
    net = parse_matpower(CASE9 + f"\nmpc.dcline = {dcline};\n", "dc.m")
    assert f"dc.m: mpc.dcline{count} is not modelled, as in MATPOWER's runopf without " \
        "toggle_dcline" in net.notes

# ----------------------------------------------------------------------------- JSON


def _lebanon() -> dict:
    case = json.loads(LEBANON13_JSON.read_text())
    case.pop("profiles")  # a copy in tmp_path has no profile file next to it
    return case


def _run_bad_json(tmp_path, case: dict, stem: str = "bad"):
    return _run_bad(tmp_path, json.dumps(case, indent=1), ".json", stem)


def test_json_invalid_syntax_names_line(tmp_path):
    lines = json.dumps(_lebanon(), indent=1).splitlines()
    i = next(k for k, ln in enumerate(lines) if '"base_mva"' in ln)
    lines[i] = lines[i] + ","  # a doubled comma
    path, msg = _run_bad(tmp_path, "\n".join(lines), ".json", "syntax")
    assert f"{path}:{i + 1}:" in msg and "invalid JSON" in msg


def test_json_missing_field(tmp_path):
    case = _lebanon()
    del case["generators"][0]["pmax_mw"]
    _, msg = _run_bad_json(tmp_path, case)
    assert "generators[0].pmax_mw" in msg and "required" in msg.lower()


def test_json_unknown_field(tmp_path):
    case = _lebanon()
    case["buses"][2]["vmax"] = 1.1
    _, msg = _run_bad_json(tmp_path, case)
    assert "buses[2].vmax" in msg


@pytest.mark.parametrize(
    "section, pos, key, field",
    [
        ("loads", 2, "bus", "loads[2].bus"),
        ("generators", 0, "bus", "generators[0].bus"),
        ("branches", 5, "to", "branches[5].to"),
        ("solar", 1, "bus", "solar[1].bus"),
    ],
)
def test_json_unknown_bus(tmp_path, section, pos, key, field):
    case = _lebanon()
    case[section][pos][key] = 99
    _, msg = _run_bad_json(tmp_path, case)
    assert field in msg and "unknown bus 99" in msg


def test_json_unknown_load_of_participant(tmp_path):
    case = _lebanon()
    case["controllable_demand"][3]["load"] = "L99"
    _, msg = _run_bad_json(tmp_path, case)
    assert "controllable_demand[3].load" in msg and "L99" in msg


def test_json_nan(tmp_path):
    case = _lebanon()
    case["branches"][0]["r_pu"] = float("nan")
    text = json.dumps(case, indent=1)
    assert "NaN" in text
    _, msg = _run_bad(tmp_path, text, ".json", "nan")
    assert "branches[0].r_pu" in msg and "finite" in msg


@pytest.mark.parametrize(
    "section, pos, value, field",
    [
        ("buses", 5, 4, "buses[5].id"),
        ("loads", 1, "L1", "loads[1].id"),
        ("generators", None, None, "generators[1].id"),
        ("controllable_demand", 6, "DC1", "controllable_demand[6].id"),
    ],
)
def test_json_duplicate_ids(tmp_path, section, pos, value, field):
    case = _lebanon()
    if pos is None:
        case[section].append(copy.deepcopy(case[section][0]))
    else:
        case[section][pos]["id"] = value
    _, msg = _run_bad_json(tmp_path, case)
    assert field in msg and "twice" in msg


def test_json_two_reference_buses(tmp_path):
    case = _lebanon()
    case["buses"][7]["type"] = "ref"
    _, msg = _run_bad_json(tmp_path, case)
    assert "buses" in msg and "exactly one bus" in msg


def test_json_islanded_and_zero_impedance(tmp_path):
    case = _lebanon()
    case["branches"][3]["in_service"] = False  # 4-3: bus 3 is cut off
    _, msg = _run_bad_json(tmp_path, case, "island")
    assert "not connected to the reference bus: 3" in msg
    case = _lebanon()
    case["branches"][2].update(r_pu=0.0, x_pu=0.0)
    _, msg = _run_bad_json(tmp_path, case, "zero")
    assert "branch 3 (1-2) has zero impedance" in msg


def test_json_huge_integer_is_bad_input(tmp_path):
    """Bug (see the report): a bus id beyond int64 raises OverflowError in the loader."""
    case = _lebanon()
    case["buses"][3]["id"] = 10**30
    _run_bad_json(tmp_path, case, "bigint")


# ----------------------------------------------------------------------------- properties

FAST = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _load_text(text: str, kind: str):
    parse = parse_matpower if kind == "m" else parse_case_json
    net = parse(text, "prop")
    validate(net, "prop")
    return net


def _finite(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def radial_cases(draw):
    n = draw(st.integers(2, 6))
    ids = draw(st.lists(st.integers(1, 9999), min_size=n, max_size=n, unique=True))
    ref = draw(st.integers(0, n - 1))
    parents = [None] + [draw(st.integers(0, i - 1)) for i in range(1, n)]
    buses = []
    for i in range(n):
        vmin = draw(_finite(0.8, 1.0))
        buses.append(
            dict(
                id=ids[i],
                type=3 if i == ref else 1,
                pd=draw(st.one_of(st.just(0.0), _finite(-50, 200))),
                qd=draw(st.one_of(st.just(0.0), _finite(-50, 100))),
                gs=draw(_finite(-5, 5)),
                bs=draw(_finite(-50, 50)),
                area=draw(st.integers(1, 3)),
                kv=draw(_finite(0.1, 500)),
                vmax=vmin + draw(_finite(0.0, 0.3)),
                vmin=vmin,
            )
        )
    branches = []
    for i in range(1, n):
        f, t = (i, parents[i]) if draw(st.booleans()) else (parents[i], i)
        branches.append(
            dict(
                f=f,
                t=t,
                r=draw(_finite(0.0, 0.5)),
                x=draw(_finite(0.001, 1.0)),
                b=draw(_finite(0.0, 0.5)),
                rate=draw(_finite(0.0, 500)),
                tap=draw(st.one_of(st.just(0.0), _finite(0.9, 1.1))),
                shift=draw(_finite(-30, 30)),
                angmin=draw(_finite(-360, -1)),
                angmax=draw(_finite(1, 360)),
            )
        )
    gens = []
    for _ in range(draw(st.integers(1, 3))):
        pmin = draw(_finite(-50, 100))
        qmin = draw(_finite(-100, 0))
        gens.append(
            dict(
                bus=draw(st.integers(0, n - 1)),
                pmin=pmin,
                pmax=pmin + draw(_finite(0, 300)),
                qmin=qmin,
                qmax=qmin + draw(_finite(0, 200)),
                ramp30=draw(st.one_of(st.just(0.0), _finite(0.1, 100))),
                c2=draw(_finite(0, 1)),
                c1=draw(_finite(-10, 100)),
                c0=draw(_finite(0, 1000)),
            )
        )
    base = draw(st.sampled_from([1.0, 10.0, 100.0, 5.5]))
    return dict(base=base, buses=buses, branches=branches, gens=gens)


def _matpower_text(c: dict) -> str:
    r = repr
    ids = [b["id"] for b in c["buses"]]
    out = ["function mpc = rnd", "mpc.version = '2';", f"mpc.baseMVA = {r(c['base'])};",
           "%% bus data", "mpc.bus = ["]
    for b in c["buses"]:
        vals = [b["id"], b["type"], r(b["pd"]), r(b["qd"]), r(b["gs"]), r(b["bs"]), b["area"],
                1, 0, r(b["kv"]), 1, r(b["vmax"]), r(b["vmin"])]
        out.append("\t" + "\t".join(map(str, vals)) + ";")
    out += ["];", "mpc.gen = ["]
    for g in c["gens"]:
        vals = [ids[g["bus"]], 0, 0, r(g["qmax"]), r(g["qmin"]), 1, 100, 1, r(g["pmax"]),
                r(g["pmin"])] + [0] * 8 + [r(g["ramp30"]), 0, 0]
        out.append("\t" + "\t".join(map(str, vals)) + ";")
    out += ["];", "mpc.branch = ["]
    for br in c["branches"]:
        vals = [ids[br["f"]], ids[br["t"]], r(br["r"]), r(br["x"]), r(br["b"]), r(br["rate"]),
                0, 0, r(br["tap"]), r(br["shift"]), 1, r(br["angmin"]), r(br["angmax"])]
        out.append("\t" + ", ".join(map(str, vals)) + ";")  # commas are separators too
    out += ["];", "mpc.gencost = ["]
    for g in c["gens"]:
        out.append(f"\t2\t0\t0\t3\t{r(g['c2'])}\t{r(g['c1'])}\t{r(g['c0'])}; % a comment")
    out.append("];")
    return "\n".join(out) + "\n"


@FAST
@given(radial_cases())
def test_matpower_round_trip(c):
    net = _load_text(_matpower_text(c), "m")
    b, br, g = net.buses, net.branches, net.gens
    assert net.base_mva == c["base"]
    np.testing.assert_array_equal(b.ids, [x["id"] for x in c["buses"]])
    assert net.ref_bus == next(i for i, x in enumerate(c["buses"]) if x["type"] == 3)
    for key, arr in [("area", b.area), ("vmin", b.vmin_pu), ("vmax", b.vmax_pu),
                     ("gs", b.gs_mw), ("bs", b.bs_mvar), ("kv", b.base_kv)]:
        np.testing.assert_array_equal(arr, [x[key] for x in c["buses"]])
    np.testing.assert_array_equal(b.energy_max_pu_h, 0.0)
    has_load = [i for i, x in enumerate(c["buses"]) if x["pd"] != 0 or x["qd"] != 0]
    np.testing.assert_array_equal(net.loads.bus, has_load)
    np.testing.assert_array_equal(net.loads.p_mw, [c["buses"][i]["pd"] for i in has_load])
    np.testing.assert_array_equal(net.loads.q_mvar, [c["buses"][i]["qd"] for i in has_load])
    for key, arr in [("f", br.f), ("t", br.t), ("r", br.r_pu), ("x", br.x_pu), ("b", br.b_pu),
                     ("rate", br.rate_a_mva), ("shift", br.shift_deg),
                     ("angmin", br.angmin_deg), ("angmax", br.angmax_deg)]:
        np.testing.assert_array_equal(arr, [x[key] for x in c["branches"]])
    np.testing.assert_array_equal(br.tap, [x["tap"] or 1.0 for x in c["branches"]])
    for key, arr in [("bus", g.bus), ("pmin", g.pmin_mw), ("pmax", g.pmax_mw),
                     ("qmin", g.qmin_mvar), ("qmax", g.qmax_mvar), ("c2", g.c2),
                     ("c1", g.c1), ("c0", g.c0)]:
        np.testing.assert_array_equal(arr, [x[key] for x in c["gens"]])
    ramp = [2 * x["ramp30"] if x["ramp30"] > 0 else math.inf for x in c["gens"]]
    np.testing.assert_array_equal(g.ramp_up_mw_per_h, ramp)
    np.testing.assert_array_equal(g.ramp_down_mw_per_h, [-v for v in ramp])
    assert islanded_buses(net).size == 0


TOKENS = st.sampled_from(
    ["", "0", "-1", "1e400", "Inf", "-inf", "NaN", "nan", "abc", "]", "[", ";", "%", "'", ",",
     "{", "}", "1.5.2", "3", "4", "99", "0x10", "mpc.bus = [", "mpc.version = '1';", "\n"]
) | st.text(max_size=6) | _finite(-1e6, 1e6).map(repr) | st.integers(-5, 400).map(str)


@st.composite
def mutated_case9(draw):
    lines = CASE9.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["token", "token", "delete_line", "dup_line", "chars"]))
        i = draw(st.integers(0, len(lines) - 1))
        if op == "token":
            toks = re.split(r"(\s+)", lines[i])
            words = [k for k, tok in enumerate(toks) if tok.strip()]
            if words:
                toks[draw(st.sampled_from(words))] = draw(TOKENS)
                lines[i] = "".join(toks)
        elif op == "delete_line":
            del lines[i]
        elif op == "dup_line":
            lines.insert(i, lines[i])
        else:
            pos = draw(st.integers(0, len(lines[i])))
            cut = draw(st.integers(0, 3))
            lines[i] = lines[i][:pos] + draw(TOKENS) + lines[i][pos + cut:]
    return "\n".join(lines)


@FAST
@given(mutated_case9())
def test_matpower_mutations_parse_or_raise_case_error(text):
    try:
        _load_text(text, "m")
    except CaseError as exc:
        assert str(exc).startswith("prop")


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                max_size=3),
    max_leaves=5,
)
BASE_JSON = _lebanon()


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for k, v in enumerate(node):
            yield from _paths(v, prefix + (k,))


ALL_PATHS = [p for p in _paths(BASE_JSON) if p]


@st.composite
def mutated_json(draw):
    case = copy.deepcopy(BASE_JSON)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(ALL_PATHS))
        parent = case
        try:
            for key in path[:-1]:
                parent = parent[key]
            parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed it
        op = draw(st.sampled_from(["set", "set", "delete", "copy_sibling"]))
        if op == "set":
            parent[path[-1]] = draw(JSON_VALUES)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[path[-1]]))
        else:
            parent[draw(st.text(max_size=4))] = copy.deepcopy(parent[path[-1]])
    return json.dumps(case)


@FAST
@given(mutated_json())
def test_json_mutations_parse_or_raise_case_error(text):
    try:
        _load_text(text, "json")
    except CaseError as exc:
        assert str(exc).startswith("prop")


def test_json_deep_nesting_is_case_error():
    """Bug (see the report): json.loads' RecursionError escapes as a non-CaseError."""
    with pytest.raises(CaseError):
        parse_case_json("[" * 100_000 + "]" * 100_000, "deep.json")


def test_profile_bid_with_negative_quadratic_term_names_file_line_and_column(tmp_path):
    """A bid's A must be >= 0 (its cost convex): a negative one is refused where it is."""
    from solver.cases import case_profiles_path, load_case
    from solver.inputs import read_profiles

    net = load_case("lebanon13")
    lines = case_profiles_path("lebanon13").read_text().splitlines()
    header = lines[0].split(",")
    col = next(k for k, c in enumerate(header) if c.endswith("_a_usd_per_mw2h"))
    row = lines[4].split(",")
    row[col] = "-0.5"
    lines[4] = ",".join(row)
    bad = tmp_path / "profiles.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(CaseError, match=rf"profiles.csv:5: column {header[col]}: -0.5 < 0"):
        read_profiles(bad, net)
