"""Prometheus metrics of the API process.

* ``rff_http_requests_total{method, route, status}`` and ``rff_http_request_duration_seconds{method, route}``:
  labelled by the route *template* (``/v1/jobs/{job_id}``), never the raw path, so IDs cannot explode the
  label set; requests matching no route count under ``<unmatched>``.
* ``rff_deletion_requests_received_total`` / ``rff_deletion_request_trajectories_total``: accepted deletion
  requests (replays of an idempotent request are not counted again) and the trajectories they named.
* ``rff_intake_batch_size``: how many deletion requests each intake batch took (:mod:`service.api.intake`);
  large batches under load are what keeps the per-request cost down.
* ``rff_jobs_enqueued_total{kind}`` / ``rff_job_enqueue_failures_total{kind}``: messages sent to the broker.
* ``rff_jobs{status, kind}``: jobs by status, computed from the database at scrape time (the database is the
  system of record, so the gauge is right even across API restarts and with several API processes);
  ``rff_database_up`` is 0 when that query failed.

Each app has its own registry (tests build many apps in one process). With several uvicorn worker processes
each serves its own counters; the jobs gauge is the same from all of them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.db import get_sessionmaker
from service.models import Job, JobStatus
from service.settings import Settings

__all__ = ["UNMATCHED_ROUTE", "Metrics", "MetricsMiddleware"]

UNMATCHED_ROUTE = "<unmatched>"
_JOB_STATUSES = (JobStatus.PENDING, JobStatus.RUNNING, JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)
log = logging.getLogger(__name__)


class _JobsCollector(Collector):
    """Counts jobs by (status, kind) with one GROUP BY per scrape."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings

    def describe(self) -> Iterator[Metric]:
        # Names only: without this, registering would run collect() and query the database at app creation.
        yield GaugeMetricFamily("rff_jobs", "Jobs by status and kind (from the database).", labels=["status", "kind"])
        yield GaugeMetricFamily("rff_database_up", "1 if the jobs query of this scrape succeeded.")

    def collect(self) -> Iterator[Metric]:
        jobs = GaugeMetricFamily("rff_jobs", "Jobs by status and kind (from the database).",
                                 labels=["status", "kind"])
        up = GaugeMetricFamily("rff_database_up", "1 if the jobs query of this scrape succeeded.")
        try:
            session = get_sessionmaker(self.settings)()
            try:
                rows = session.execute(select(Job.status, Job.kind, func.count()).group_by(Job.status,
                                                                                        Job.kind)).all()
            finally:
                session.close()
        except Exception as exc:  # a scrape must not fail because the database is down; report it instead
            log.warning("metrics: jobs query failed: %s", exc)
            up.add_metric([], 0.0)
            yield up
            return
        counts: dict[tuple[str, str], int] = {(status, kind): n for status, kind, n in rows}
        kinds = sorted({kind for _, kind in counts} | {"unlearn", "train"})
        for kind in kinds:
            for status in _JOB_STATUSES:
                jobs.add_metric([status, kind], float(counts.get((status, kind), 0)))
        up.add_metric([], 1.0)
        yield jobs
        yield up


class Metrics:
    """The metric objects of one app, on their own registry."""

    def __init__(self, settings: Settings) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("rff_http_requests_total", "HTTP requests by method, route template and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("rff_http_request_duration_seconds", "HTTP request latency by route template.",
                                 ["method", "route"], registry=self.registry,
                                 buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0))
        self.deletion_requests = Counter("rff_deletion_requests_received_total",
                                         "Deletion requests accepted (replays excluded).", registry=self.registry)
        self.deletion_trajectories = Counter("rff_deletion_request_trajectories_total",
                                             "Trajectories named by accepted deletion requests.",
                                             registry=self.registry)
        self.intake_batch_size = Histogram("rff_intake_batch_size", "Deletion requests per intake batch.",
                                           registry=self.registry, buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256))
        self.enqueued = Counter("rff_jobs_enqueued_total", "Job messages sent to the broker.", ["kind"],
                                registry=self.registry)
        self.enqueue_failures = Counter("rff_job_enqueue_failures_total",
                                        "Job messages that could not be sent (the sweeper re-sends them).", ["kind"],
                                        registry=self.registry)
        self.registry.register(_JobsCollector(settings))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Pure ASGI middleware: times every HTTP request and labels it by the matched route's template."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        # The labelled children, looked up once per label set (``labels()`` validates and locks on every call).
        # Bounded: route templates × methods × statuses.
        self._counts: dict[tuple[str, str, str], Any] = {}
        self._latencies: dict[tuple[str, str], Any] = {}

    def _record(self, method: str, template: str, status: int, seconds: float) -> None:
        key = (method, template, str(status))
        count = self._counts.get(key)
        if count is None:
            count = self._counts[key] = self.metrics.requests.labels(*key)
        latency = self._latencies.get(key[:2])
        if latency is None:
            latency = self._latencies[key[:2]] = self.metrics.latency.labels(method, template)
        count.inc()
        latency.observe(seconds)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        sent = False

        async def send_wrapper(message: Message) -> None:
            nonlocal status, sent
            if message["type"] == "http.response.start":
                status, sent = int(message["status"]), True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except BaseException:
            if not sent:
                status = 500
            raise
        finally:
            route: Any = scope.get("route")
            template = getattr(route, "path", None) or UNMATCHED_ROUTE
            self._record(scope.get("method", ""), template, status, time.perf_counter() - start)
