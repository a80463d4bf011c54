"""Prometheus metrics of one app instance (own registry, so several apps can live in one process)."""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import error_response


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


class RequestMetricsMiddleware:
    """Pure ASGI middleware: request count/latency per route template, and a request body size limit."""

    def __init__(self, app: ASGIApp, *, metrics: ServiceMetrics, max_body_bytes: int) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _content_length(scope)
        if length is not None and length > self.max_body_bytes:
            response = error_response(
                413, "PayloadTooLarge", f"The request body is larger than {self.max_body_bytes} bytes."
            )
            await response(scope, receive, send)
            return
        start = time.perf_counter()
        status: dict[str, Any] = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "GET")
            self.metrics.requests.labels(method, template, str(status["code"])).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - start)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
