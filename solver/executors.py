"""The executor rule, the one place it is written: which executor runs ALADIN's and ADMM's
area agents (serial, process or ray) and on which Ray cluster. The settings, the command
line and the clearing engine all apply it; the executors themselves are in
:mod:`solver.agents`. Imports nothing heavy, so the settings can read it."""

from __future__ import annotations

from typing import Literal, get_args

ExecutorKind = Literal["serial", "process", "ray"]
EXECUTORS: tuple[str, ...] = get_args(ExecutorKind)


ExecutorKind = Literal["serial", "process", "ray"]
EXECUTORS: tuple[str, ...] = get_args(ExecutorKind)


def where_agents_run(kind: str | None, address: str | None) -> tuple[str, str | None]:
    """The executor rule, the one place it is written: the area agents run on ``kind``
    (serial, process or ray) when it is given, else on Ray when a cluster's ``address`` is
    given, else serially; an address (blank: none) only with ray. Returns (kind, address or
    None); ValueError saying what is wrong, for the caller to put under its option's name."""
    address = (address or "").strip() or None
    if kind is None:
        kind = "ray" if address else "serial"
    if kind not in EXECUTORS:
        raise ValueError(f"unknown executor {kind!r} ({', '.join(EXECUTORS)})")
    if address and kind != "ray":
        raise ValueError(f"a Ray cluster's address ({address}) with executor {kind}: the area "
                         "agents run on a cluster only with executor ray")
    return kind, address
