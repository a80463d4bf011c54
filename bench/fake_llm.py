"""A tiny, real OpenAI-compatible HTTP server for benchmarks: every chat completion answers after a fixed delay.

The answer is a JSON object valid under the request's `response_format` schema (json_schema or json_object
with schema), built from the schema itself, so any of the method's prompts (decision, reflection, landmarks,
scene) gets a usable reply. Decisions (a schema with an `action` enum of option letters, "A" = stop):

- `fixed`: move to option B at every step, stop once the prompt's step number reaches `--stop-at`;
- `random`: a seeded random walk: a uniformly random move option each step, stopping after a number of steps
  drawn (per instruction) uniformly from 3 to 7. This is the random-walk baseline played through the same
  harness.

Every answer carries a realistic `usage`: prompt and completion tokens ≈ characters / 4, and
`prompt_tokens_details.cached_tokens` as a server holding only its last sequence in a prefix cache would report
it (the common prefix of this request's text with the previous request's text and answer, whoever sent it).

Run: `python -m bench.fake_llm --port 8123 --delay-ms 500 [--mode random]`. It speaks HTTP/1.1 with
keep-alive on asyncio streams and sleeps with asyncio, so it never serialises concurrent callers.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import math
import os
import random
import re
import subprocess
import sys
import time
from types import TracebackType
from typing import Any

import httpx

from bench.processes import SOURCE_ROOT, free_port

_STEP = re.compile(r"Action options \(step (\d+)\)")
_INSTRUCTION = re.compile(r"^Instruction: (.*)$", re.MULTILINE)


def _text(length: int, word: str = "ok") -> str:
    out = word
    while len(out) < length:
        out += " " + word
    return out[:length] if length > 0 else out


def instance(schema: dict[str, Any], pick: dict[str, Any]) -> Any:
    """A value valid under a (small, closed) JSON schema; `pick` maps property names to chosen values."""
    if "enum" in schema:
        return schema["enum"][0]
    kind = schema.get("type")
    if kind == "object":
        props: dict[str, Any] = schema.get("properties", {})
        out = {}
        for name, sub in props.items():
            value = pick.get(name)
            ok = value is not None and ("enum" not in sub or value in sub["enum"])
            out[name] = value if ok else instance(sub, {})
        return out
    if kind == "array":
        return [instance(schema.get("items", {}), {}) for _ in range(int(schema.get("minItems", 0)))]
    if kind == "integer":
        return int(schema.get("minimum", 0))
    if kind == "number":
        return float(schema.get("minimum", 0.0))
    if kind == "boolean":
        return False
    low, high = int(schema.get("minLength", 1)), int(schema.get("maxLength", 40))
    return _text(max(low, min(high, 24)), "fake")


def _schema_of(body: dict[str, Any]) -> dict[str, Any] | None:
    fmt = body.get("response_format") or {}
    if fmt.get("type") == "json_schema":
        return (fmt.get("json_schema") or {}).get("schema")
    if fmt.get("type") == "json_object":
        return fmt.get("schema")
    return None


def _user_text(body: dict[str, Any]) -> str:
    for msg in reversed(body.get("messages", [])):
        if msg.get("role") == "user":
            content = msg.get("content")
            if isinstance(content, list):
                return " ".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
            return str(content or "")
    return ""


def decide_letter(letters: list[str], prompt: str, *, mode: str, stop_at: int, seed: int) -> str:
    """The option letter a decision answer names (A = stop)."""
    found = _STEP.search(prompt)
    step = int(found.group(1)) if found else 1
    moves = [x for x in letters if x != "A"]
    if mode == "random":
        match = _INSTRUCTION.search(prompt)
        key = match.group(1) if match else prompt[:200]
        digest = hashlib.sha256(f"{seed}:{key}".encode()).digest()
        length = 3 + digest[0] % 5
        if step > length or not moves:
            return "A"
        return random.Random(f"{seed}:{key}:{step}").choice(moves)
    if step >= stop_at or not moves:
        return "A"
    return moves[0]


def answer(body: dict[str, Any], *, mode: str = "fixed", stop_at: int = 6, seed: int = 0) -> str:
    """The assistant content for one chat completion request."""
    schema = _schema_of(body)
    prompt = _user_text(body)
    if schema is None:
        letters = re.findall(r"\b([A-Z]{1,2})\. ", prompt) or ["A"]
        letter = decide_letter(letters, prompt, mode=mode, stop_at=stop_at, seed=seed)
        return json.dumps({"thinking": "fake thinking", "planning": "fake planning", "action": letter})
    pick: dict[str, Any] = {}
    action = (schema.get("properties") or {}).get("action") or {}
    if schema.get("title") == "decision" and "enum" in action:
        pick["action"] = decide_letter(list(action["enum"]), prompt, mode=mode, stop_at=stop_at, seed=seed)
    return json.dumps(instance(schema, pick))


def request_text(body: dict[str, Any]) -> str:
    """The request's messages as one text, roles marked (what the usage counts are computed from)."""
    out = []
    for msg in body.get("messages", []):
        content = msg.get("content")
        if isinstance(content, list):
            content = " ".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
        out.append(f"<|{msg.get('role', 'user')}|>\n{content or ''}\n")
    return "".join(out) + "<|assistant|>\n"


def usage_of(prompt: str, content: str, previous: str) -> dict[str, Any]:
    """OpenAI-shaped usage: tokens ≈ characters / 4; cached = the common prefix with `previous`."""
    prompt_tokens = math.ceil(len(prompt) / 4)
    completion_tokens = math.ceil(len(content) / 4)
    shared = len(os.path.commonprefix([previous, prompt])) if previous else 0
    cached = min(shared // 4, max(prompt_tokens - 1, 0))
    return {
        "prompt_tokens": prompt_tokens,
        "completion_tokens": completion_tokens,
        "total_tokens": prompt_tokens + completion_tokens,
        "prompt_tokens_details": {"cached_tokens": cached},
    }


def completion(content: str, model: str, usage: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "id": f"chatcmpl-fake-{time.time_ns()}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        ],
        "usage": usage or {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
    }


class FakeLLM:
    """The server: asyncio streams, HTTP/1.1 keep-alive, POST /v1/chat/completions and GET /v1/models."""

    def __init__(self, *, delay_s: float, mode: str, stop_at: int, seed: int) -> None:
        self.delay_s = delay_s
        self.mode = mode
        self.stop_at = stop_at
        self.seed = seed
        self.calls = 0
        self._last = ""  # the last request's text and answer: the "prefix cache" of usage_of()

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                lines = head.decode("latin-1").split("\r\n")
                method, path, _ = lines[0].split(" ", 2)
                headers = {
                    k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)
                }
                size = int(headers.get("content-length", "0"))
                raw = await reader.readexactly(size) if size else b""
                status, payload = await self.route(method, path, raw)
                data = json.dumps(payload).encode()
                writer.write(
                    f"HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {len(data)}\r\n"
                    "connection: keep-alive\r\n\r\n".encode()
                    + data
                )
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError, ValueError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def route(self, method: str, path: str, raw: bytes) -> tuple[str, dict[str, Any]]:
        if method == "GET" and path.rstrip("/").endswith("/models"):
            return "200 OK", {"object": "list", "data": [{"id": "fake", "object": "model"}]}
        if method != "POST" or not path.rstrip("/").endswith("/chat/completions"):
            return "404 Not Found", {"error": {"message": f"no route {method} {path}"}}
        try:
            body = json.loads(raw or b"{}")
        except json.JSONDecodeError:
            return "400 Bad Request", {"error": {"message": "the body is not JSON"}}
        self.calls += 1
        await asyncio.sleep(self.delay_s)
        content = answer(body, mode=self.mode, stop_at=self.stop_at, seed=self.seed)
        prompt = request_text(body)
        usage = usage_of(prompt, content, self._last)
        self._last = prompt + content
        return "200 OK", completion(content, str(body.get("model", "fake")), usage)


async def serve(port: int, llm: FakeLLM) -> None:
    server = await asyncio.start_server(llm.handle, "127.0.0.1", port, backlog=1024)
    async with server:
        await server.serve_forever()


class FakeLLMServer:
    """Runs the fake server in a subprocess (so its work never competes with the caller's event loop)."""

    def __init__(
        self, *, delay_ms: float = 500.0, mode: str = "fixed", stop_at: int = 6, seed: int = 0
    ) -> None:
        self.delay_ms = delay_ms
        self.mode = mode
        self.stop_at = stop_at
        self.seed = seed
        self.port = 0
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def start(self) -> FakeLLMServer:
        self.port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "bench.fake_llm",
            "--port",
            str(self.port),
            "--delay-ms",
            str(self.delay_ms),
            "--mode",
            self.mode,
            "--stop-at",
            str(self.stop_at),
            "--seed",
            str(self.seed),
        ]
        self._proc = subprocess.Popen(cmd, cwd=SOURCE_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
                raise RuntimeError(f"the fake LLM server exited: {err[-2000:]}")
            try:
                if httpx.get(f"{self.base_url}/models", timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                time.sleep(0.05)
        self.stop()
        raise RuntimeError("the fake LLM server did not start in 30 s")

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)

    def __enter__(self) -> FakeLLMServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="fake OpenAI-compatible chat server for benchmarks")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--delay-ms", type=float, default=500.0)
    parser.add_argument("--mode", choices=("fixed", "random"), default="fixed")
    parser.add_argument("--stop-at", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    llm = FakeLLM(delay_s=args.delay_ms / 1000.0, mode=args.mode, stop_at=args.stop_at, seed=args.seed)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve(args.port, llm))


if __name__ == "__main__":
    main()
