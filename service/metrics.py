"""Prometheus metrics of one app (its own `CollectorRegistry`, exposed at GET /metrics).

  shellpga_http_request_duration_seconds{method, route, status}   time to the response's start
  shellpga_jobs{kind, state}              jobs in the database by state (read at scrape time)
  shellpga_jobs_finished_total{kind, state}
  shellpga_build_duration_seconds          successful model builds
  shellpga_models_loaded                   models in the registry
  shellpga_frames_fitted_total{transport}  frames fitted (transport: websocket, rest, job)
  shellpga_fit_frame_seconds{transport}    per-frame fitting latency (a frame's first answer)
  shellpga_frames_refined_total            provisional frames replaced by their exact fit
  shellpga_fit_sessions_open               fit sessions with a live stream
  shellpga_model_op_seconds{op}            projection, reconstruction, editing, variation sampling
  shellpga_compiled_kernels                executables the element kernels hold in this process
                                           (one per kernel and chunk size: it stops growing)

The service layer increments its own through `services.metrics`: `metrics.frames_fitted.labels("websocket").inc()`,
`metrics.fit_seconds.labels("websocket").observe(seconds)`, `metrics.model_op_seconds.labels(
"project").observe(seconds)`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from shellpga.core import compiled_executables

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class _JobsByState(Collector):
    def __init__(self, counts: Callable[[], dict[tuple[str, str], int]]):
        self._counts = counts

    def collect(self):
        family = GaugeMetricFamily(
            "shellpga_jobs", "Jobs by kind and state", labels=["kind", "state"]
        )
        try:
            counts = self._counts()
        except Exception:  # the database is unreachable: report nothing rather than fail /metrics
            counts = {}
        for (kind, state), n in sorted(counts.items()):
            family.add_metric([kind, state], n)
        yield family


class _CompiledKernels(Collector):
    def collect(self):
        family = GaugeMetricFamily(
            "shellpga_compiled_kernels",
            "Executables the element kernels hold (one per kernel and chunk size)",
        )
        family.add_metric([], compiled_executables())
        yield family


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_seconds = Histogram(
            "shellpga_http_request_duration_seconds",
            "HTTP request latency (to the start of the response)",
            ["method", "route", "status"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.jobs_finished = Counter(
            "shellpga_jobs_finished_total",
            "Jobs that ended, by final state",
            ["kind", "state"],
            registry=r,
        )
        self.build_seconds = Histogram(
            "shellpga_build_duration_seconds",
            "Duration of successful model builds",
            buckets=(1, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, 7200),
            registry=r,
        )
        self.models_loaded = Gauge("shellpga_models_loaded", "Models in memory", registry=r)
        self.frames_fitted = Counter(
            "shellpga_frames_fitted_total", "Marker frames fitted", ["transport"], registry=r
        )
        self.frames_refined = Counter(
            "shellpga_frames_refined_total",
            "Provisional frames replaced by their exact fit",
            registry=r,
        )
        self.fit_seconds = Histogram(
            "shellpga_fit_frame_seconds",
            "Latency of fitting one marker frame",
            ["transport"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.fit_sessions_open = Gauge(
            "shellpga_fit_sessions_open", "Fit sessions with a stream open", registry=r
        )
        self.model_op_seconds = Histogram(
            "shellpga_model_op_seconds",
            "Latency of model operations (project, reconstruct, edit, variation)",
            ["op"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self._jobs_collector: _JobsByState | None = None
        r.register(_CompiledKernels())

    def watch_jobs(self, counts: Callable[[], dict[tuple[str, str], int]]) -> None:
        """Report `counts()` ((kind, state) -> n) as shellpga_jobs at every scrape."""
        if self._jobs_collector is None:
            self._jobs_collector = _JobsByState(counts)
            self.registry.register(self._jobs_collector)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class RequestMetricsMiddleware:
    """ASGI middleware observing request latency by route template (not raw path: no id
    explosion), measured to the start of the response (streams would otherwise count their
    whole life)."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        observed = False

        def observe(status: int) -> None:
            nonlocal observed
            if observed:
                return
            observed = True
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.request_seconds.labels(scope["method"], template, str(status)).observe(
                time.perf_counter() - start
            )

        async def send_observed(message):
            if message["type"] == "http.response.start":
                observe(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_observed)
        except Exception:
            observe(500)
            raise
