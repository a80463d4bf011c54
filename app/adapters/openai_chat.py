"""ChatModel over any OpenAI-compatible /v1/chat/completions endpoint (OpenAI, vLLM, Ollama, llama.cpp, ...).

Token usage comes from the response's ``usage``: ``prompt_tokens`` and ``completion_tokens`` everywhere, and the
prompt tokens served from the server's prefix cache where the server says so: OpenAI and vLLM
(``usage.prompt_tokens_details.cached_tokens``), llama.cpp's own C++ server (``timings.cache_n``, or
``prompt_tokens_details`` in newer builds), DeepSeek (``usage.prompt_cache_hit_tokens``). Servers that report no
cache figure at all (llama-cpp-python's server up to at least 0.3.36, Ollama) get an estimate when
``estimate_cached`` is on (the default): the prompt tokens times the share of this request's text that is a common
prefix of the previous request's text plus its answer, i.e. what a server holding only its last sequence in the KV
cache (llama.cpp's single slot) can reuse at best. Such counts are flagged ``cached_estimated``; docs/benchmarks.md
checks them against llama-cpp-python's own log ("N prefix-match hit, remaining M prompt tokens to eval").
"""

from __future__ import annotations

import email.utils
import os
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx
from tenacity import AsyncRetrying, RetryCallState, retry_if_exception_type, stop_after_attempt

from app.core.decision import TokenUsage
from app.core.observation import is_image_data
from app.core.ports import ChatMessage, Completion, ImagePart, LLMError, LLMTimeout

SchemaMode = Literal["auto", "json_schema", "json_object_schema", "json_object", "none"]
ResolvedMode = Literal["json_schema", "json_object_schema", "json_object", "none"]

# The order "auto" tries the response_format forms in; each is dropped when the server rejects it.
AUTO_ORDER: tuple[ResolvedMode, ...] = ("json_schema", "json_object_schema", "json_object", "none")
# Status codes with which a server rejects a response_format form it does not understand (llama.cpp: 500).
FORM_REJECTED = frozenset({400, 422, 500})
RETRY_STATUS = frozenset({429, 500, 502, 503, 504})


@dataclass(frozen=True)
class LLMUsage:
    """What the last call cost: tokens when the server reports them, wall time, attempts, the form used."""

    prompt_tokens: int | None
    completion_tokens: int | None
    total_tokens: int | None
    latency_ms: float
    attempts: int
    schema_mode: ResolvedMode
    finish_reason: str | None
    # Prompt tokens served from the server's prefix cache: as reported, or estimated (None: neither).
    cached_tokens: int | None = None
    cached_estimated: bool = False

    def tokens(self) -> TokenUsage:
        """The core's view of this call (unknown counts are 0)."""
        return TokenUsage(
            calls=1,
            prompt_tokens=self.prompt_tokens or 0,
            completion_tokens=self.completion_tokens or 0,
            cached_tokens=self.cached_tokens or 0,
            cached_estimated=self.cached_estimated,
        )


class _Retryable(Exception):
    """A failure worth another attempt (429, 5xx, timeout, connection error)."""

    def __init__(self, message: str, *, retry_after: float | None = None, timeout: bool = False) -> None:
        super().__init__(message)
        self.retry_after = retry_after
        self.timeout = timeout


class _FormRejected(Exception):
    """While probing, the server refused this response_format form."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status


class OpenAIChatModel:
    """An async OpenAI-compatible chat client with retries, response_format negotiation and image parts."""

    def __init__(
        self,
        base_url: str,
        model: str,
        *,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_retries: int = 3,
        backoff_s: float = 0.5,
        backoff_max_s: float = 8.0,
        retry_after_max_s: float = 30.0,
        schema_mode: SchemaMode = "auto",
        supports_vision: bool = False,
        transport: httpx.AsyncBaseTransport | None = None,
        estimate_cached: bool = True,
    ) -> None:
        if max_retries < 0:
            raise ValueError("max_retries must be 0 or more")
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        self.model = model
        self.supports_vision = supports_vision
        self.schema_mode: SchemaMode = schema_mode
        self.timeout = timeout
        self.max_retries = max_retries
        self.retry_after_max_s = retry_after_max_s
        self.url = chat_completions_url(base_url)
        self.usage: LLMUsage | None = None
        self.estimate_cached = estimate_cached
        # The text of the last answered request and its answer, for the cached-token estimate.
        self._last_sequence = ""
        self._resolved: ResolvedMode | None = None if schema_mode == "auto" else schema_mode
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        headers = {"Accept": "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._client = httpx.AsyncClient(
            headers=headers,
            timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
            transport=transport,
        )

    # -- lifecycle ------------------------------------------------------------------------------------------
    async def aclose(self) -> None:
        """Close the underlying HTTP connection pool."""
        await self._client.aclose()

    async def __aenter__(self) -> OpenAIChatModel:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    @property
    def resolved_schema_mode(self) -> ResolvedMode | None:
        """The response_format form in use: fixed by the setting, or what "auto" found (None until known)."""
        return self._resolved

    # -- ChatModel ------------------------------------------------------------------------------------------
    async def complete(
        self,
        messages: Sequence[ChatMessage],
        *,
        json_schema: dict[str, Any] | None = None,
        max_tokens: int = 512,
        temperature: float = 0.0,
    ) -> Completion:
        """The assistant's text and the call's token usage; raises LLMTimeout / LLMError after the retries."""
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [self._message(m) for m in messages],
            "max_tokens": max_tokens,
            "temperature": temperature,
        }
        sequence = sequence_text(messages)
        if json_schema is None:
            return await self._call(body, "none", probing=False, sequence=sequence)
        if self._resolved is not None:
            return await self._call(
                with_format(body, self._resolved, json_schema),
                self._resolved,
                probing=False,
                sequence=sequence,
            )
        rejected: list[str] = []
        for i, mode in enumerate(AUTO_ORDER):
            last = i == len(AUTO_ORDER) - 1
            try:
                done = await self._call(
                    with_format(body, mode, json_schema), mode, probing=not last, sequence=sequence
                )
            except _FormRejected as exc:
                rejected.append(f"{mode} ({exc})")
                continue
            self._resolved = mode
            return done
        raise LLMError(f"the LLM at {self.url} rejected every response_format form: {'; '.join(rejected)}")

    # -- internals ------------------------------------------------------------------------------------------
    def _message(self, message: ChatMessage) -> dict[str, Any]:
        if not message.images or not self.supports_vision:
            return {"role": message.role, "content": message.text}
        content: list[dict[str, Any]] = [{"type": "text", "text": message.text}]
        urls = [url for url in map(image_url, message.images) if url is not None]
        if not urls:
            return {"role": message.role, "content": message.text}
        content.extend({"type": "image_url", "image_url": {"url": url}} for url in urls)
        return {"role": message.role, "content": content}

    def _wait(self, state: RetryCallState) -> float:
        exc = state.outcome.exception() if state.outcome else None
        if isinstance(exc, _Retryable) and exc.retry_after is not None:
            return min(max(exc.retry_after, 0.0), self.retry_after_max_s)
        # Exponential backoff with full jitter on top: base·2^(n-1), capped, plus U(0, base).
        base = min(self.backoff_s * 2 ** (state.attempt_number - 1), self.backoff_max_s)
        return base + random.uniform(0.0, self.backoff_s)

    async def _call(
        self, body: dict[str, Any], mode: ResolvedMode, *, probing: bool, sequence: str = ""
    ) -> Completion:
        started = time.perf_counter()
        attempts = 0
        retrying = AsyncRetrying(
            stop=stop_after_attempt(self.max_retries + 1),
            wait=self._wait,
            retry=retry_if_exception_type(_Retryable),
            reraise=True,
        )
        try:
            async for attempt in retrying:
                with attempt:
                    attempts += 1
                    data = await self._post(body, probing=probing)
        except _Retryable as exc:
            tries = f"{attempts} attempt{'s' if attempts != 1 else ''}"
            if exc.timeout:
                raise LLMTimeout(
                    f"the LLM at {self.url} did not answer within {self.timeout:g} s ({tries})"
                ) from exc
            raise LLMError(f"the LLM at {self.url} failed after {tries}: {exc}") from exc
        text, finish = _content(data, self.url)
        raw_usage = data.get("usage")
        usage: dict[str, Any] = raw_usage if isinstance(raw_usage, dict) else {}
        prompt_tokens = _int(usage.get("prompt_tokens"))
        cached = reported_cached_tokens(data)
        estimated = False
        if cached is None and self.estimate_cached and prompt_tokens:
            cached = estimate_cached_tokens(prompt_tokens, self._last_sequence, sequence)
            estimated = True
        self._last_sequence = sequence + text
        self.usage = LLMUsage(
            prompt_tokens=prompt_tokens,
            completion_tokens=_int(usage.get("completion_tokens")),
            total_tokens=_int(usage.get("total_tokens")),
            latency_ms=(time.perf_counter() - started) * 1000.0,
            attempts=attempts,
            schema_mode=mode,
            finish_reason=finish,
            cached_tokens=cached,
            cached_estimated=estimated,
        )
        return Completion(text, self.usage.tokens())

    async def _post(self, body: dict[str, Any], *, probing: bool) -> dict[str, Any]:
        try:
            resp = await self._client.post(self.url, json=body)
        except httpx.TimeoutException as exc:
            raise _Retryable(f"timed out ({type(exc).__name__})", timeout=True) from exc
        except httpx.TransportError as exc:
            raise _Retryable(f"could not connect ({type(exc).__name__}: {exc})") from exc
        if resp.status_code == 200:
            try:
                data = resp.json()
            except ValueError as exc:
                raise LLMError(f"the LLM at {self.url} answered 200 with a body that is not JSON") from exc
            if not isinstance(data, dict):
                raise LLMError(f"the LLM at {self.url} answered 200 with JSON that is not an object")
            return data
        detail = _detail(resp)
        if probing and resp.status_code in FORM_REJECTED:
            raise _FormRejected(resp.status_code, detail)
        if resp.status_code in RETRY_STATUS:
            raise _Retryable(
                f"HTTP {resp.status_code}: {detail}",
                retry_after=parse_retry_after(resp.headers.get("retry-after")),
            )
        raise LLMError(f"the LLM at {self.url} refused the request with HTTP {resp.status_code}: {detail}")


def reported_cached_tokens(data: dict[str, Any]) -> int | None:
    """Prompt tokens served from the prefix cache as the server reports them, or None when it says nothing."""
    raw = data.get("usage")
    usage: dict[str, Any] = raw if isinstance(raw, dict) else {}
    details = usage.get("prompt_tokens_details")
    if isinstance(details, dict) and _int(details.get("cached_tokens")) is not None:
        return _int(details.get("cached_tokens"))  # OpenAI, vLLM, newer llama.cpp
    if _int(usage.get("prompt_cache_hit_tokens")) is not None:
        return _int(usage.get("prompt_cache_hit_tokens"))  # DeepSeek
    timings = data.get("timings")
    if isinstance(timings, dict) and _int(timings.get("cache_n")) is not None:
        return _int(timings.get("cache_n"))  # llama.cpp's C++ server
    return None


def sequence_text(messages: Sequence[ChatMessage]) -> str:
    """The request's messages as one text, roles marked, in order (what a chat template renders, roughly)."""
    return "".join(f"<|{m.role}|>\n{m.text}\n" for m in messages) + "<|assistant|>\n"


def estimate_cached_tokens(prompt_tokens: int, previous: str, current: str) -> int:
    """Prompt tokens a single-sequence prefix cache can reuse: the common prefix of the previous request (with its
    answer) and this one, as a share of this request's text, times its prompt tokens. At least one token is
    always evaluated, as llama.cpp does."""
    if not previous or not current or prompt_tokens <= 0:
        return 0
    shared = len(os.path.commonprefix([previous, current]))
    return max(0, min(prompt_tokens - 1, int(prompt_tokens * shared / len(current))))


def chat_completions_url(base_url: str) -> str:
    """The endpoint for a base URL: host only → /v1/chat/completions; a path (…/v1, …/openai) → /chat/completions."""
    url = base_url.rstrip("/")
    if url.endswith("/chat/completions"):
        return url
    if urlsplit(url).path in ("", "/"):
        return url + "/v1/chat/completions"
    return url + "/chat/completions"


def with_format(body: dict[str, Any], mode: ResolvedMode, schema: dict[str, Any]) -> dict[str, Any]:
    """The request body with response_format in the given form."""
    out = dict(body)
    if mode == "json_schema":
        name = "".join(c if c.isalnum() or c in "_-" else "_" for c in str(schema.get("title") or "response"))
        out["response_format"] = {
            "type": "json_schema",
            "json_schema": {"name": name[:64], "schema": schema, "strict": True},
        }
    elif mode == "json_object_schema":
        out["response_format"] = {"type": "json_object", "schema": schema}
    elif mode == "json_object":
        out["response_format"] = {"type": "json_object"}
    return out


def image_url(image: ImagePart) -> str | None:
    """A data URL for the image: a `data:image/...;base64,` URL as given, bare base64 as one (type sniffed, JPEG by
    default). None for anything else (a URL to fetch, from an observation stored before the schema refused them):
    the client never hands the LLM server a URL it might fetch."""
    data = image.data.strip()
    if not is_image_data(data):
        return None
    if data[:5].lower() == "data:":
        return data
    mime = "image/jpeg"
    for prefix, kind in (("iVBORw0KGgo", "image/png"), ("R0lGOD", "image/gif"), ("UklGR", "image/webp")):
        if data.startswith(prefix):
            mime = kind
    return f"data:{mime};base64,{data}"


def parse_retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delta-seconds or an HTTP date); None when absent/invalid."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(float(value), 0.0)
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max((when - datetime.now(UTC)).total_seconds(), 0.0)


def _detail(resp: httpx.Response) -> str:
    try:
        data = resp.json()
    except ValueError:
        text = resp.text
    else:
        err = data.get("error") if isinstance(data, dict) else None
        if isinstance(err, dict) and err.get("message"):
            text = str(err["message"])
        elif isinstance(err, str):
            text = err
        else:
            text = str(data.get("detail", data)) if isinstance(data, dict) else str(data)
    text = " ".join(text.split())
    return (text[:300] + "…") if len(text) > 300 else (text or resp.reason_phrase)


def _content(data: dict[str, Any], url: str) -> tuple[str, str | None]:
    choices = data.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        raise LLMError(f"the LLM at {url} answered without any choices")
    choice = choices[0]
    message = choice.get("message") or {}
    content = message.get("content")
    if isinstance(content, list):
        content = "".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
    if not isinstance(content, str) or not content.strip():
        refusal = message.get("refusal")
        why = f" (refusal: {refusal})" if refusal else ""
        raise LLMError(f"the LLM at {url} returned an empty answer{why}")
    return content, choice.get("finish_reason")


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None
