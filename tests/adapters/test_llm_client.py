"""OpenAIChatModel against a real HTTP server (uvicorn on a loopback port) that plays scripted behaviours."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from app.adapters.openai_chat import OpenAIChatModel, chat_completions_url, image_url, parse_retry_after
from app.core.ports import ChatMessage, ChatModel, ImagePart, LLMError, LLMTimeout

SCHEMA = {
    "title": "decision",
    "type": "object",
    "properties": {"action": {"type": "string", "enum": ["A", "B"]}},
    "required": ["action"],
    "additionalProperties": False,
}
USER = [ChatMessage("user", "Pick one.")]


def _ok(content: str = '{"action": "B"}') -> JSONResponse:
    return JSONResponse(
        {
            "id": "x",
            "object": "chat.completion",
            "choices": [
                {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
            ],
            "usage": {"prompt_tokens": 11, "completion_tokens": 5, "total_tokens": 16},
        }
    )


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"message": message, "type": "test"}}, status_code=status, headers=headers)


class Recorder:
    """Requests seen per test key, and the scripted behaviour of each scenario."""

    def __init__(self) -> None:
        self.requests: dict[str, list[dict[str, Any]]] = defaultdict(list)

    async def handle(self, request: Request) -> Response:
        scenario, key = request.path_params["scenario"], request.path_params["key"]
        body = await request.json()
        seen = self.requests[key]
        seen.append({"body": body, "headers": dict(request.headers), "t": time.monotonic()})
        n = len(seen)
        fmt = (body.get("response_format") or {}).get("type")
        if scenario == "ok":
            return _ok()
        if scenario == "flaky":  # 429, 503, then success
            return [_error(429, "slow down"), _error(503, "overloaded"), _ok()][min(n, 3) - 1]
        if scenario == "retry_after":
            return _error(429, "slow down", {"Retry-After": "1"}) if n == 1 else _ok()
        if scenario == "bad_request":
            return _error(400, "messages must not be empty")
        if scenario == "always_503":
            return _error(503, "overloaded")
        if scenario == "slow":  # far past every timeout the tests set: a client that waits for it is wrong
            await asyncio.sleep(10.0)
            return _ok()
        if scenario == "llamalike":  # llama-cpp-python: OpenAI's json_schema form → 500
            if fmt == "json_schema":
                return _error(500, "Input should be 'text' or 'json_object'")
            return _ok()
        if scenario == "plain_only":  # rejects every response_format
            if fmt is not None:
                return _error(
                    422 if fmt == "json_object" and "schema" not in body["response_format"] else 400,
                    "response_format is not supported",
                )
            return _ok("Action: B")
        if scenario == "empty":
            return JSONResponse(
                {"choices": [{"message": {"role": "assistant", "content": None, "refusal": "I cannot help"}}]}
            )
        return _error(404, "unknown scenario")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def server() -> Iterator[tuple[str, Recorder]]:
    recorder = Recorder()
    app = Starlette(
        routes=[Route("/{scenario}/{key}/v1/chat/completions", recorder.handle, methods=["POST"])]
    )
    port = _free_port()
    config = uvicorn.Config(
        app, host="127.0.0.1", port=port, log_level="warning", timeout_graceful_shutdown=1
    )
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not srv.started:
        if time.monotonic() > deadline:
            raise RuntimeError("the test HTTP server did not start within 10 s")
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}", recorder
    srv.should_exit = True
    thread.join(timeout=5)


def _client(
    server: tuple[str, Recorder], scenario: str, **kw: Any
) -> tuple[OpenAIChatModel, list[dict[str, Any]]]:
    base, recorder = server
    key = uuid.uuid4().hex
    kw.setdefault("backoff_s", 0.01)
    kw.setdefault("backoff_max_s", 0.05)
    return OpenAIChatModel(f"{base}/{scenario}/{key}/v1", "test-model", **kw), recorder.requests[key]


async def test_plain_call_body_usage_and_no_auth_header(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "ok")
    assert isinstance(llm, ChatModel)
    async with llm:
        done = await llm.complete(USER, max_tokens=33, temperature=0.2)
    assert done.text == '{"action": "B"}'
    assert (done.usage.calls, done.usage.prompt_tokens, done.usage.completion_tokens) == (1, 11, 5)
    body = seen[0]["body"]
    assert body["model"] == "test-model" and body["max_tokens"] == 33 and body["temperature"] == 0.2
    assert body["messages"] == [{"role": "user", "content": "Pick one."}]
    assert "response_format" not in body
    assert "authorization" not in seen[0]["headers"]
    assert llm.usage is not None
    assert (llm.usage.prompt_tokens, llm.usage.completion_tokens, llm.usage.total_tokens) == (11, 5, 16)
    assert llm.usage.attempts == 1 and llm.usage.finish_reason == "stop"


async def test_bearer_header(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "ok", api_key="sk-test-123")
    async with llm:
        await llm.complete(USER)
        await llm.complete(USER)
    assert [r["headers"]["authorization"] for r in seen] == ["Bearer sk-test-123"] * 2


async def test_retries_429_and_503_then_succeeds(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "flaky", max_retries=3)
    async with llm:
        assert (await llm.complete(USER)).text == '{"action": "B"}'
    assert len(seen) == 3 and llm.usage is not None and llm.usage.attempts == 3


async def test_retry_after_is_honoured(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "retry_after", max_retries=2)
    async with llm:
        await llm.complete(USER)
    assert len(seen) == 2
    gap = seen[1]["t"] - seen[0]["t"]
    assert gap >= 0.95, f"the retry came {gap:.2f} s after a 429 with Retry-After: 1"
    # the reported latency is the whole call, the wait for the retry included
    assert llm.usage is not None and llm.usage.attempts == 2 and llm.usage.latency_ms >= 950.0
    # Without the header the same client backs off for only ~10 ms (backoff_s=0.01).
    llm2, seen2 = _client(server, "flaky", max_retries=3)
    async with llm2:
        await llm2.complete(USER)
    assert seen2[2]["t"] - seen2[0]["t"] < 0.9


async def test_retries_exhausted_raise_llm_error(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "always_503", max_retries=2)
    async with llm:
        with pytest.raises(LLMError, match=r"failed after 3 attempts: HTTP 503: overloaded") as info:
            await llm.complete(USER)
    assert not isinstance(info.value, LLMTimeout) and len(seen) == 3


async def test_400_is_not_retried(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "bad_request", max_retries=3)
    async with llm:
        with pytest.raises(LLMError, match=r"HTTP 400: messages must not be empty"):
            await llm.complete(USER)
    assert len(seen) == 1


async def test_timeout_raises_llm_timeout_after_retries(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "slow", timeout=0.3, max_retries=1)
    started = time.monotonic()
    async with llm:
        with pytest.raises(LLMTimeout, match=r"did not answer within 0.3 s \(2 attempts\)"):
            await llm.complete(USER)
    assert len(seen) == 2 and time.monotonic() - started < 5.0  # never waited for the 10 s answer


async def test_connection_refused_is_retried_then_llm_error() -> None:
    llm = OpenAIChatModel(f"http://127.0.0.1:{_free_port()}", "m", max_retries=2, backoff_s=0.01)
    async with llm:
        with pytest.raises(LLMError, match=r"failed after 3 attempts: could not connect"):
            await llm.complete(USER)


async def test_auto_mode_falls_back_from_500_to_json_object_schema(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "llamalike", max_retries=3)
    assert llm.resolved_schema_mode is None
    async with llm:
        assert (await llm.complete(USER, json_schema=SCHEMA)).text == '{"action": "B"}'
        assert llm.resolved_schema_mode == "json_object_schema"
        await llm.complete(USER, json_schema=SCHEMA)
    forms = [r["body"]["response_format"] for r in seen]
    assert forms[0] == {
        "type": "json_schema",
        "json_schema": {"name": "decision", "schema": SCHEMA, "strict": True},
    }
    # The 500 was a rejected form, not retried; the second call goes straight to the form that worked.
    assert forms[1:] == [{"type": "json_object", "schema": SCHEMA}] * 2
    assert llm.usage is not None and llm.usage.schema_mode == "json_object_schema"


async def test_auto_mode_reaches_plain_when_every_form_is_rejected(server: tuple[str, Recorder]) -> None:
    llm, seen = _client(server, "plain_only")
    async with llm:
        assert (await llm.complete(USER, json_schema=SCHEMA)).text == "Action: B"
        assert llm.resolved_schema_mode == "none"
    types = [(r["body"].get("response_format") or {}).get("type") for r in seen]
    assert types == ["json_schema", "json_object", "json_object", None]
    assert (
        "schema" in seen[1]["body"]["response_format"] and "schema" not in seen[2]["body"]["response_format"]
    )


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        (
            "json_schema",
            {"type": "json_schema", "json_schema": {"name": "decision", "schema": SCHEMA, "strict": True}},
        ),
        ("json_object_schema", {"type": "json_object", "schema": SCHEMA}),
        ("json_object", {"type": "json_object"}),
        ("none", None),
    ],
)
async def test_fixed_schema_modes(server: tuple[str, Recorder], mode: Any, expected: Any) -> None:
    llm, seen = _client(server, "ok", schema_mode=mode)
    async with llm:
        await llm.complete(USER, json_schema=SCHEMA)
    assert seen[0]["body"].get("response_format") == expected and llm.resolved_schema_mode == mode


async def test_images_as_content_parts_only_for_vision(server: tuple[str, Recorder]) -> None:
    msg = ChatMessage(
        "user",
        "What is here?",
        [
            ImagePart("/9j/4AAQSkZJRg"),
            ImagePart("data:image/png;base64,iVBORw0KGgo="),
            ImagePart("https://x.org/a.png"),
        ],
    )
    seeing, seen = _client(server, "ok", supports_vision=True)
    async with seeing:
        await seeing.complete([ChatMessage("system", "You see."), msg])
    system, user = seen[0]["body"]["messages"]
    assert system == {"role": "system", "content": "You see."}
    assert user["content"] == [
        {"type": "text", "text": "What is here?"},
        {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64,/9j/4AAQSkZJRg"}},
        {"type": "image_url", "image_url": {"url": "data:image/png;base64,iVBORw0KGgo="}},
    ]  # the remote URL is never forwarded (the LLM server might fetch it)
    blind, seen2 = _client(server, "ok", supports_vision=False)
    async with blind:
        await blind.complete([msg])
    assert seen2[0]["body"]["messages"] == [{"role": "user", "content": "What is here?"}]


async def test_empty_answer_is_an_error(server: tuple[str, Recorder]) -> None:
    llm, _ = _client(server, "empty")
    async with llm:
        with pytest.raises(LLMError, match="empty answer \\(refusal: I cannot help\\)"):
            await llm.complete(USER)


async def test_an_injected_transport_carries_every_call_and_missing_usage_is_none() -> None:
    calls: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(200, json={"choices": [{"message": {"content": "hi"}}]})

    llm = OpenAIChatModel("http://llm.local", "m", transport=httpx.MockTransport(handler))
    async with llm:
        assert (await llm.complete(USER)).text == "hi"
        assert (await llm.complete(USER)).text == "hi"
    assert [str(c.url) for c in calls] == ["http://llm.local/v1/chat/completions"] * 2
    assert llm.usage is not None and llm.usage.prompt_tokens is None
    assert llm.usage.cached_tokens is None and llm.usage.tokens().prompt_tokens == 0


def _answer(content: str, usage: dict[str, Any], **extra: Any) -> httpx.Response:
    body = {"choices": [{"message": {"content": content}, "finish_reason": "stop"}], "usage": usage, **extra}
    return httpx.Response(200, json=body)


@pytest.mark.parametrize(
    ("extra", "usage_extra"),
    [
        ({}, {"prompt_tokens_details": {"cached_tokens": 64}}),  # OpenAI, vLLM
        ({}, {"prompt_cache_hit_tokens": 64}),  # DeepSeek
        ({"timings": {"cache_n": 64, "prompt_n": 36}}, {}),  # llama.cpp's C++ server
    ],
)
async def test_cached_tokens_as_the_server_reports_them(
    extra: dict[str, Any], usage_extra: dict[str, Any]
) -> None:
    usage = {"prompt_tokens": 100, "completion_tokens": 7, "total_tokens": 107, **usage_extra}
    llm = OpenAIChatModel(
        "http://llm.local", "m", transport=httpx.MockTransport(lambda r: _answer("ok", usage, **extra))
    )
    async with llm:
        done = await llm.complete(USER)
    assert (done.usage.prompt_tokens, done.usage.cached_tokens, done.usage.completion_tokens) == (100, 64, 7)
    assert not done.usage.cached_estimated and llm.usage is not None and llm.usage.cached_tokens == 64


async def test_cached_tokens_are_estimated_from_the_shared_prefix_when_unreported() -> None:
    """llama-cpp-python's server reports no cache figure: the client estimates what a one-sequence prefix
    cache reuses (the common prefix with the previous request and its answer)."""
    usage = {"prompt_tokens": 200, "completion_tokens": 5, "total_tokens": 205}
    llm = OpenAIChatModel(
        "http://llm.local", "m", transport=httpx.MockTransport(lambda r: _answer("ok", usage))
    )
    fixed = "You are a robot. " * 40
    async with llm:
        first = await llm.complete([ChatMessage("system", fixed), ChatMessage("user", "step 1")])
        second = await llm.complete([ChatMessage("system", fixed), ChatMessage("user", "step 2")])
        other = await llm.complete([ChatMessage("system", "Something else. " * 40), ChatMessage("user", "x")])
    assert first.usage.cached_tokens == 0 and first.usage.cached_estimated
    assert second.usage.cached_estimated and 180 <= second.usage.cached_tokens <= 199
    assert other.usage.cached_tokens < 10
    off = OpenAIChatModel(
        "http://llm.local",
        "m",
        estimate_cached=False,
        transport=httpx.MockTransport(lambda r: _answer("ok", usage)),
    )
    async with off:
        await off.complete(USER)
        again = await off.complete(USER)
    assert again.usage.cached_tokens == 0 and not again.usage.cached_estimated


def test_helpers() -> None:
    assert chat_completions_url("http://h:8000") == "http://h:8000/v1/chat/completions"
    assert chat_completions_url("http://h:8000/v1/") == "http://h:8000/v1/chat/completions"
    assert (
        chat_completions_url("https://g.com/v1beta/openai/") == "https://g.com/v1beta/openai/chat/completions"
    )
    assert chat_completions_url("http://h/v1/chat/completions") == "http://h/v1/chat/completions"
    assert image_url(ImagePart("iVBORw0KGgoX")) == "data:image/png;base64,iVBORw0KGgoX"
    assert image_url(ImagePart("data:image/gif;base64,R0l")) == "data:image/gif;base64,R0l"
    assert (
        parse_retry_after("2.5") == 2.5
        and parse_retry_after(None) is None
        and parse_retry_after("soon") is None
    )
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0
    with pytest.raises(ValueError):
        OpenAIChatModel("http://h", "m", max_retries=-1)
