"""The market's named values, one definition each: a run's status and where its prices came
from (docs/market.md, "Run status"), a participant's kind and its baseline method. String
enums: stored, compared and serialized as their values."""

from __future__ import annotations

from enum import StrEnum


class RunStatus(StrEnum):
    QUEUED = "queued"  # created at its gate, waiting for the solver thread
    RUNNING = "running"
    SUCCEEDED = "succeeded"  # prices published (see its price source)
    FAILED = "failed"  # the fallback chain ran out, or the run raised: no prices
    MISSED = "missed"  # no run before the interval began (the service was down)
    ABANDONED = "abandoned"  # still open when its interval ended
    SUSPENDED = "suspended"  # the operator had suspended the market
    CANCELLED = "cancelled"  # by the operator; a later run of its interval supersedes it


OPEN = (RunStatus.QUEUED, RunStatus.RUNNING)
FINAL = tuple(s for s in RunStatus if s not in OPEN)


class PriceSource(StrEnum):
    ALADIN = "aladin"  # the market's method (DEMPC_METHOD), or a fallback to ...
    CENTRALIZED = "centralized"
    ADMM = "admm"
    PREVIOUS_PLAN = "previous_plan"  # the previous run's plan, shifted one interval
    NONE = "none"  # the run published no prices


class ParticipantKind(StrEnum):
    FLEXIBLE_LOAD = "flexible_load"  # a load at a bus that bids to reduce (docs/market.md)
    GENERATOR = "generator"  # dispatchable generation at a bus that offers to produce
    STORAGE = "storage"  # a battery at a bus that charges and discharges


class BaselineMethod(StrEnum):
    """How a flexible load's baseline is had (``app.market.baselines``), the operator's
    choice for each participant (never the participant's own)."""

    X_OF_Y = "x_of_y"  # the default: the X highest of the last Y like days, adjusted
    METER_BEFORE = "meter_before"  # the interval before the dispatch, held
    DECLARED = "declared"  # the participant's own forecast at gate closure
