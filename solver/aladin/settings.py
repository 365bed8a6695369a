"""ALADIN's options: ``AladinSettings``, and the choices its string options name.

What each option does is its docstring here; the history of its value and the measurements
that chose it: docs/aladin.md, "Settings: what each does and the measurements that chose
its value".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from solver import condense
from solver.centralized import IpoptSettings

StepRule = Literal["full", "damped", "auto"]
CoordinatorKind = Literal["auto", "full", "condensed", "interior"]
Convexify = Literal["flip", "shift", "dominant"]  # ``condense.CONVEXIFIERS``
WarmPenalties = Literal["keep", "reset"]


def _check_choice(name: str, value: str, choices: object) -> None:
    """ValueError unless ``value`` is one of the Literal ``choices``."""
    options = get_args(choices)
    if value not in options:
        *rest, last = (repr(o) for o in options)
        raise ValueError(f"{name} {value!r}: {', '.join(rest)} or {last}")


@dataclass(frozen=True)
class AladinSettings:
    """The paper's schedule as defaults (rho 1e2 -> 1e5 x1.5, mu 1e3 x2, full steps), but
    mu goes on to 1e8. The string options are checked on construction (ValueError)."""

    rho0: float = 1e2
    """The local proximal penalty rho at the first iteration (scaled cost units)."""
    rho_max: float = 1e5
    """rho's cap."""
    rho_factor: float = 1.5
    """rho's growth per iteration."""
    mu0: float = 1e3
    """The coordination QP's penalty mu on its consensus slack, at the first iteration."""
    mu_max: float = 1e8
    """mu's cap."""
    mu_factor: float = 2.0
    """mu's growth per iteration."""
    slack_admittance_power: float = 1.0
    """Each consensus row's QP slack penalty is mu y^power (y: its ties' admittance, clipped)."""
    prox_admittance_power: float = 0.5
    """... and its two variables' local proximal weight rho y^power."""
    eps: float = 1e-6
    """Stop: the consensus violation (max abs, p.u./rad) at most this, and a test below: ..."""
    dual_eps: float = 1e-6
    """... the dual residual rho ||Sigma (y - z)||_inf (scaled cost units) at most this, ..."""
    step_eps: float = 1e-7
    """... or the QP step ||dy||_inf alone at most this ..."""
    step_accept: float = 1e-7
    """... with the QP step at most this too; ..."""
    plateau: int = 5
    """... or consensus <= eps over the last this many iterations ..."""
    plateau_rel: float = 1e-8
    """... with the objective within this (relative) over them; ..."""
    model_eps: float | None = 1e-8
    """... or the QP's model of the objective changing by at most this (relative; None: off)."""
    model_accept: float | None = 1e-7
    """The dual-residual and step tests count only where the model changes by at most this."""
    loose_tol: float | None = 1e-5
    """IPOPT's tol of the warm local solves while consensus > loose_above (None: all exact)."""
    loose_above: float = 1e-3
    """The consensus violation above which the local solves are loose."""
    max_iter: int = 50
    """The most ALADIN iterations."""
    alpha: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """The update's steps: a1 on (y - z), a2 on dy, a3 on the lambda step."""
    step_rule: StepRule = "auto"
    """Steps: "full"; "damped" (halved while consensus grows); "auto": damped once it diverges."""
    step_min: float = 1 / 16
    """The damped rule's smallest step."""
    cost_scale: float | None = None
    """The objective's divisor (None: per solve, baseMVA x the mean marginal cost)."""
    flip_until: float = 1e-3
    """The areas' Hessians convexified while consensus is above this (and at loose steps)."""
    second_order: bool = True
    """The exact QP's step with a second-order correction (Nocedal & Wright, sec. 18.3)."""
    hess_floor: float = 1e-4
    """The floor of the convexified Hessians' eigenvalues (and of the dominant rows)."""
    active_tol: float = 1e-6
    """Rows within this of a limit: the primal active-set method's start (and a cold guess's)."""
    qp_max_rounds: int = 2000
    """The primal active-set method's most rounds in one coordination QP."""
    qp_guess_rounds: int = 4
    """Primal-dual active-set rounds tried first, from the last QP's working set."""
    coordinator: CoordinatorKind = "auto"
    """The QP solved whole ("full") or area-condensed ("interior", "condensed"); "auto": by size."""
    interior_from: int = 200000
    """With "auto": "interior" from this many QP variables, "full" below."""
    condensed_rounds: int = 30
    """The condensed coordinator's primal-dual rounds before the full QP decides."""
    convexify: Convexify = "flip"
    """How the Hessians are made positive definite: "flip", "dominant" or "shift"."""
    interior_iter: int = 60
    """The interior coordinator's most interior-point iterations."""
    interior_sigma: float = 0.1
    """... its centering."""
    interior_tol: float = 1e-10
    """... the residuals and complementarity it reaches ..."""
    interior_stall: float = 1e-7
    """... or, complementarity met, residuals stalled (no tenfold gain in 10) at most this."""
    polish_rounds: int = 2
    """Condensed active-set rounds polishing the interior coordinator's solution."""
    warm_penalties: WarmPenalties = "keep"
    """Across MPC steps: "keep" the last rho and mu, or "reset" them to rho0 and mu0."""
    ipopt: IpoptSettings = field(
        default_factory=lambda: IpoptSettings(tol=1e-10, bound_relax=0.0)
    )
    """The local solves' IPOPT: tight, and exact bounds (no bound relaxation)."""

    def __post_init__(self) -> None:
        _check_choice("step_rule", self.step_rule, StepRule)
        _check_choice("warm_penalties", self.warm_penalties, WarmPenalties)
        _check_choice("coordinator", self.coordinator, CoordinatorKind)
        condense.check_convexify(self.convexify)
