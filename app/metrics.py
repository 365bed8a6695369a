"""The service's Prometheus metrics (prometheus-client), one registry per service.

Counted in the process that did the work (Prometheus sums replicas): the runs it executed
and the intervals its scheduler recorded, the bids its API took or refused, its HTTP
latencies, its webhook deliveries. The market's health is read from the database at each
scrape (``market_health``), so every replica reports the same value (take its max, not its
sum)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics

from app.enums import PriceSource, RunStatus

disable_created_metrics()  # no *_created series: they double what is exported


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.runs = Counter("dempc_runs", "Runs that reached their final state",
                            ["status", "price_source"], registry=r)
        self.run_seconds = Histogram(
            "dempc_run_duration_seconds", "From a run's start (its gate) to its publication",
            buckets=(0.25, 0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300), registry=r)
        self.solve_seconds = Histogram(
            "dempc_solve_seconds", "The market method's solve of a run",
            buckets=(0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 300), registry=r)
        self.iterations = Histogram(
            "dempc_aladin_iterations", "ALADIN iterations of a run",
            buckets=(1, 2, 3, 4, 5, 7, 10, 15, 20, 30, 50, 100), registry=r)
        self.consensus = Gauge("dempc_consensus_violation",
                               "ALADIN's consensus violation of the last run (max |Ax - b|)",
                               registry=r)
        self.last_interval = Gauge("dempc_last_cleared_interval_timestamp_seconds",
                                   "The binding interval of the last run that published",
                                   registry=r)
        self.fallbacks = Counter("dempc_fallbacks", "Runs whose prices did not come from the "
                                 "market's method", ["price_source"], registry=r)
        self.missed = Counter("dempc_missed_intervals", "Intervals recorded missed (no run "
                              "before they started) or suspended", ["status"], registry=r)
        self.late = Counter("dempc_late_runs", "Runs published after their interval began",
                            registry=r)
        self.bids_accepted = Counter("dempc_bids_accepted", "Bids accepted", registry=r)
        self.bids_refused = Counter("dempc_bids_refused", "Bid requests refused, by reason "
                                    "(the problem type)", ["reason"], registry=r)
        self.webhooks = Counter("dempc_webhook_notifications", "OpenADR webhook "
                                "notifications, by outcome", ["outcome"], registry=r)
        self.http = Histogram("dempc_http_request_duration_seconds", "HTTP requests, by "
                              "route template", ["method", "route", "status"], registry=r,
                              buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5,
                                       10))
        self.degraded = Gauge("dempc_market_degraded", "1 while the market is degraded (a "
                              "run of fallbacks: DEMPC_DEGRADED_AFTER_FALLBACKS runs in a row "
                              "without the market method's own prices), else 0; from the "
                              "database at scrape time", registry=r)
        self.fallbacks_in_a_row = Gauge("dempc_fallbacks_in_a_row", "The latest runs in a "
                                        "row without the market method's own prices (fell "
                                        "back or failed); from the database at scrape time",
                                        registry=r)

    def run_finished(self, run: Any, method: str, wall_seconds: float) -> None:
        """A run this process executed (its row after the last write), and the wall time
        from its start to its publication."""
        self.runs.labels(run.status, run.price_source or PriceSource.NONE).inc()
        self.run_seconds.observe(wall_seconds)
        if run.solve_seconds is not None:
            self.solve_seconds.observe(run.solve_seconds)
        if method == "aladin" and run.iterations is not None:
            self.iterations.observe(run.iterations)
            if run.consensus_violation is not None:
                self.consensus.set(run.consensus_violation)
        if run.price_source is not None and run.price_source != method:
            self.fallbacks.labels(run.price_source).inc()
        elif run.status == RunStatus.FAILED:
            self.fallbacks.labels(PriceSource.NONE).inc()
        if run.late:
            self.late.inc()
        if run.status == RunStatus.SUCCEEDED:
            self.last_interval.set(run.interval_start.timestamp())

    def market_health(self, health: Any) -> None:
        """The market's health (``app.market.state.Health``) as the database has it now."""
        self.degraded.set(1 if health.degraded else 0)
        self.fallbacks_in_a_row.set(health.fallbacks_in_a_row)

    def interval_recorded(self, status: str) -> None:
        self.runs.labels(status, PriceSource.NONE).inc()
        self.missed.labels(status).inc()
