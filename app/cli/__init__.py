"""The ``dempc`` command: the solver's commands (``solve``, ``simulate``:
:mod:`app.cli.solving`) and the market service's (``serve``, ``scheduler``, ``demo``,
``rerun``, ``db``: :mod:`app.cli.service`) on one Typer application."""

from __future__ import annotations

import logging
import sys

import numpy as np
import typer

from app.cli import service, solving

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help=(
        "dempc-market: a transactive energy market for a Community Choice Aggregator. "
        "Solves the economic MPC multi-period AC optimal power flow of a feeder "
        "(centralized IPOPT, or distributed over control areas with ALADIN) and reports "
        "dispatch, locational marginal prices and cleared demand response."
    ),
)


@app.callback()
def _root() -> None:
    """dempc-market command line."""


app.command()(solving.solve)
app.command()(solving.simulate)
app.add_typer(service.db_app, name="db")
app.command()(service.serve)
app.command()(service.scheduler)
app.command()(service.demo)
app.command()(service.rerun)


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    np.set_printoptions(precision=4, suppress=True)
    app()
