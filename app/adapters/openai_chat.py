"""ChatModel over any OpenAI-compatible /v1/chat/completions endpoint (OpenAI, vLLM, Ollama, llama.cpp, ...)."""

from __future__ import annotations

import email.utils
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx
from tenacity import AsyncRetrying, RetryCallState, retry_if_exception_type, stop_after_attempt

from app.core.ports import ChatMessage, ImagePart, LLMError, LLMTimeout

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
    ) -> str:
        """The assistant's text; raises LLMTimeout / LLMError after the retries are spent."""
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [self._message(m) for m in messages],
            "max_tokens": max_tokens,
            "temperature": temperature,
        }
        if json_schema is None:
            return await self._call(body, "none", probing=False)
        if self._resolved is not None:
            return await self._call(
                with_format(body, self._resolved, json_schema), self._resolved, probing=False
            )
        rejected: list[str] = []
        for i, mode in enumerate(AUTO_ORDER):
            last = i == len(AUTO_ORDER) - 1
            try:
                text = await self._call(with_format(body, mode, json_schema), mode, probing=not last)
            except _FormRejected as exc:
                rejected.append(f"{mode} ({exc})")
                continue
            self._resolved = mode
            return text
        raise LLMError(f"the LLM at {self.url} rejected every response_format form: {'; '.join(rejected)}")

    # -- internals ------------------------------------------------------------------------------------------
    def _message(self, message: ChatMessage) -> dict[str, Any]:
        if not message.images or not self.supports_vision:
            return {"role": message.role, "content": message.text}
        content: list[dict[str, Any]] = [{"type": "text", "text": message.text}]
        content.extend({"type": "image_url", "image_url": {"url": image_url(img)}} for img in message.images)
        return {"role": message.role, "content": content}

    def _wait(self, state: RetryCallState) -> float:
        exc = state.outcome.exception() if state.outcome else None
        if isinstance(exc, _Retryable) and exc.retry_after is not None:
            return min(max(exc.retry_after, 0.0), self.retry_after_max_s)
        # Exponential backoff with full jitter on top: base·2^(n-1), capped, plus U(0, base).
        base = min(self.backoff_s * 2 ** (state.attempt_number - 1), self.backoff_max_s)
        return base + random.uniform(0.0, self.backoff_s)

    async def _call(self, body: dict[str, Any], mode: ResolvedMode, *, probing: bool) -> str:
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
        self.usage = LLMUsage(
            prompt_tokens=_int(usage.get("prompt_tokens")),
            completion_tokens=_int(usage.get("completion_tokens")),
            total_tokens=_int(usage.get("total_tokens")),
            latency_ms=(time.perf_counter() - started) * 1000.0,
            attempts=attempts,
            schema_mode=mode,
            finish_reason=finish,
        )
        return text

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


def image_url(image: ImagePart) -> str:
    """An http(s)/data URL as given; bare base64 becomes a data URL (type sniffed, JPEG by default)."""
    data = image.data.strip()
    if data.startswith(("http://", "https://", "data:")):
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
