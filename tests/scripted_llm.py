"""A scripted ChatModel for tests: it stands in for a hosted LLM we cannot reach from here."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from app.core.ports import ChatMessage


class ScriptedLLM:
    """Answers from a script (text, or an exception to raise) and records each call."""

    def __init__(
        self, script: Sequence[str | Exception], *, model: str = "scripted", vision: bool = False
    ) -> None:
        self.model = model
        self.supports_vision = vision
        self.script = list(script)
        self.calls: list[dict[str, Any]] = []

    async def complete(
        self,
        messages: Sequence[ChatMessage],
        *,
        json_schema: dict[str, Any] | None = None,
        max_tokens: int = 512,
        temperature: float = 0.0,
    ) -> str:
        self.calls.append({"messages": list(messages), "schema": json_schema, "max_tokens": max_tokens})
        if not self.script:
            raise AssertionError("the LLM was called more often than scripted")
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        return item
