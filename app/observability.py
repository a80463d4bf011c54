"""Prometheus metrics of one service process (its own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest


class ServiceMetrics:
    """Counters and histograms exported at /metrics."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "sevln_http_requests_total",
            "HTTP requests",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "sevln_http_request_seconds",
            "HTTP request latency",
            ["method", "route"],
            buckets=(0.002, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.28, 2.56, 5.12),
            registry=self.registry,
        )
        self.steps = Counter("sevln_steps_total", "Decided steps", ["policy"], registry=self.registry)
        self.step_overhead = Histogram(
            "sevln_step_overhead_seconds",
            "Server time per step outside the policy/LLM",
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32),
            registry=self.registry,
        )
        self.sessions = Counter("sevln_sessions_created_total", "Sessions created", registry=self.registry)
        self.jobs = Counter("sevln_jobs_total", "Job outcomes", ["kind", "outcome"], registry=self.registry)
        self.events = Counter("sevln_events_total", "Events written", ["type"], registry=self.registry)
        self.ws_dropped = Counter(
            "sevln_ws_dropped_total",
            "WebSocket subscribers dropped for being too slow",
            registry=self.registry,
        )
        self.ws_subscribers = Gauge(
            "sevln_ws_subscribers", "Open event subscriptions", registry=self.registry
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
