"""Prometheus metrics, in a registry per app (so tests can run several apps in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

STAGE_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "warpgrasp_requests_total",
            "HTTP requests by route and status code",
            ["route", "code"],
            registry=self.registry,
        )
        self.errors = Counter(
            "warpgrasp_errors_total",
            "error responses by status code",
            ["code"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "warpgrasp_request_seconds",
            "request latency by route",
            ["route"],
            buckets=STAGE_BUCKETS,
            registry=self.registry,
        )
        self.stage = Histogram(
            "warpgrasp_stage_seconds",
            "pipeline stage latency",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "warpgrasp_in_flight",
            "frames admitted and not finished: running or queued (one whose request passed its "
            "deadline stays until the worker is done with it)",
            registry=self.registry,
        )
        self.replica = Gauge(
            "warpgrasp_replica_info",
            "which replica these figures are of (1; set under Ray Serve, where each replica "
            "counts its own requests)",
            ["replica", "node"],
            registry=self.registry,
        )
        self.objects = Counter(
            "warpgrasp_objects_total",
            "objects returned by label",
            ["label"],
            registry=self.registry,
        )
