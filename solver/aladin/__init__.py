"""ALADIN, the distributed EMPC ACOPF (docs/aladin.md).

``settings`` holds ``AladinSettings``; ``kkt`` the coordination QP's KKT solves;
``coordinators`` the coordination QP of each iteration; ``solver`` ``AladinSolver``, the
iterations. The partition and the base shared with ADMM are ``solver.distributed``'s; they
are named here too, as they were before this package.
"""

from solver.aladin.kkt import _Kkt
from solver.aladin.settings import AladinSettings
from solver.aladin.solver import AladinSolver
from solver.distributed import (
    ADMITTANCE_CAP,
    AladinWarm,
    DistributedSolver,
    check_area_map,
    partition,
)

__all__ = [
    "ADMITTANCE_CAP",
    "AladinSettings",
    "AladinSolver",
    "AladinWarm",
    "DistributedSolver",
    "_Kkt",
    "check_area_map",
    "partition",
]
