"""A scripted ChatModel for tests: it stands in for a hosted LLM we cannot reach from here."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from app.adapters.openai_chat import estimate_cached_tokens, sequence_text
from app.core.decision import TokenUsage
from app.core.ports import ChatMessage, Completion


class ScriptedLLM:
    """Answers from a script (text, a Completion, or an exception to raise) and records each call.

    A text answer reports a usage like a server with a one-sequence prefix cache would: prompt tokens ≈
    characters / 4, completion tokens likewise, cached tokens = the common prefix with the previous call (the
    estimate app.adapters.openai_chat makes, so flagged estimated)."""

    def __init__(
        self, script: Sequence[str | Completion | Exception], *, model: str = "scripted", vision: bool = False
    ) -> None:
        self.model = model
        self.supports_vision = vision
        self.script = list(script)
        self.calls: list[dict[str, Any]] = []
        self._last = ""

    async def complete(
        self,
        messages: Sequence[ChatMessage],
        *,
        json_schema: dict[str, Any] | None = None,
        max_tokens: int = 512,
        temperature: float = 0.0,
    ) -> Completion:
        self.calls.append({"messages": list(messages), "schema": json_schema, "max_tokens": max_tokens})
        if not self.script:
            raise AssertionError("the LLM was called more often than scripted")
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        if isinstance(item, Completion):
            return item
        sequence = sequence_text(messages)
        prompt = math.ceil(len(sequence) / 4)
        usage = TokenUsage(
            calls=1,
            prompt_tokens=prompt,
            completion_tokens=math.ceil(len(item) / 4),
            cached_tokens=estimate_cached_tokens(prompt, self._last, sequence),
            cached_estimated=True,
        )
        self._last = sequence + item
        return Completion(item, usage)
