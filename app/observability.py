"""Prometheus metrics of one service process (its own registry, so several apps can live in one process), and
the filter that keeps API keys out of the server's logs."""

from __future__ import annotations

import logging
import re
from typing import TYPE_CHECKING
from urllib.parse import unquote_plus

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

if TYPE_CHECKING:
    from app.core.decision import TokenUsage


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
        self.event_reads = Counter(
            "sevln_event_log_reads_total",
            "Reads of the event log by this process's tail (outcome ok or error)",
            ["outcome"],
            registry=self.registry,
        )
        self.event_gaps = Counter(
            "sevln_event_log_gaps_total",
            "Event ids the tail waited for: empty (proven never committed), skipped (not seen in time, "
            "watched as late), late (delivered after being skipped), filled_late",
            ["resolution"],
            registry=self.registry,
        )
        self.ws_subscribers = Gauge(
            "sevln_ws_subscribers", "Open event subscriptions", registry=self.registry
        )
        self.llm_tokens = Counter(
            "sevln_llm_tokens_total",
            "LLM tokens by kind (prompt, completion, cached: prompt tokens served from the LLM server's prefix "
            "cache, estimated by the client where the server reports none) and call (decide, landmarks, "
            "describe, reflect)",
            ["kind", "call"],
            registry=self.registry,
        )
        self.llm_calls = Counter(
            "sevln_llm_calls_total", "Answered LLM calls by call", ["call"], registry=self.registry
        )

    def count_llm_usage(self, call: str, usage: TokenUsage) -> None:
        """Add one LLM call's (or one step's) usage to the token counters."""
        self.llm_calls.labels(call).inc(usage.calls)
        self.llm_tokens.labels("prompt", call).inc(usage.prompt_tokens)
        self.llm_tokens.labels("completion", call).inc(usage.completion_tokens)
        self.llm_tokens.labels("cached", call).inc(usage.cached_tokens)

    def render(self) -> bytes:
        return generate_latest(self.registry)


# A WebSocket client may send its key as `?token=…` (browsers cannot set headers on a WebSocket); uvicorn logs
# the request line with its query string. A parameter is matched by its name as the server reads it (percent-
# decoded) in any case, so `?%74oken=` or `&TOKEN=` is redacted too; the name is kept as sent, only the value goes.
_PARAM = re.compile(r"(?<![^?&;\s\"'])([^=&;?#\s\"']+)=([^&;#\s\"']*)")
SECRET_PARAMS = frozenset({"token", "access_token", "api_key", "apikey", "key"})
SERVER_LOGGERS = ("uvicorn.access", "uvicorn.error")


def _param_name(raw: str) -> str:
    """A query parameter's name as a server decodes it (decoded until stable, so `%2574oken` counts too)."""
    name = raw
    for _ in range(3):
        decoded = unquote_plus(name)
        if decoded == name:
            break
        name = decoded
    return name.strip().lower()


def _redact_param(match: re.Match[str]) -> str:
    if match.group(2) and _param_name(match.group(1)) in SECRET_PARAMS:
        return f"{match.group(1)}=[redacted]"
    return match.group(0)


def redact(text: str) -> str:
    """The text with the value of every `token=` (or `api_key=`, `key=`, `access_token=`) query parameter
    replaced, the name matched after percent-decoding and in any case."""
    if "=" not in text:
        return text
    return _PARAM.sub(_redact_param, text)


class TokenRedaction(logging.Filter):
    """Rewrites a log record's message and arguments so that no `token=` value reaches a handler."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def redact_tokens_in_server_logs() -> None:
    """Attach TokenRedaction to uvicorn's loggers once (they log request lines and WebSocket handshakes)."""
    for name in SERVER_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, TokenRedaction) for f in logger.filters):
            logger.addFilter(TokenRedaction())
