"""The decision triple <T, P, A> of one step."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class Action(BaseModel):
    """Move to a listed candidate viewpoint, or stop."""

    model_config = ConfigDict(frozen=True)

    type: Literal["move", "stop"]
    viewpoint_id: str | None = None

    @classmethod
    def move(cls, viewpoint_id: str) -> Action:
        return cls(type="move", viewpoint_id=viewpoint_id)

    @classmethod
    def stop(cls) -> Action:
        return cls(type="stop")

    def wire(self) -> dict[str, str]:
        """The contract form: {"type": "stop"} or {"type": "move", "viewpoint_id": ...}."""
        if self.type == "stop":
            return {"type": "stop"}
        return {"type": "move", "viewpoint_id": str(self.viewpoint_id)}


class TokenUsage(BaseModel):
    """Tokens that LLM calls cost: prompt (of which cached: served from the server's prefix cache) and
    completion. ``cached_estimated`` says that some cached count is the client's estimate, made because the
    server reported none (app.adapters.openai_chat explains how). Adding two usages sums them."""

    model_config = ConfigDict(frozen=True)

    calls: int = Field(default=0, ge=0)
    prompt_tokens: int = Field(default=0, ge=0)
    completion_tokens: int = Field(default=0, ge=0)
    cached_tokens: int = Field(default=0, ge=0)
    cached_estimated: bool = False

    def __add__(self, other: TokenUsage) -> TokenUsage:
        return TokenUsage(
            calls=self.calls + other.calls,
            prompt_tokens=self.prompt_tokens + other.prompt_tokens,
            completion_tokens=self.completion_tokens + other.completion_tokens,
            cached_tokens=self.cached_tokens + other.cached_tokens,
            cached_estimated=self.cached_estimated or other.cached_estimated,
        )

    @property
    def cached_share(self) -> float:
        """Cached prompt tokens / prompt tokens (0 when there were none)."""
        return self.cached_tokens / self.prompt_tokens if self.prompt_tokens else 0.0


class Decision(BaseModel):
    """Thinking, planning and action for one step, with flags the caller may want to see."""

    step_index: int
    viewpoint_id: str
    thinking: str
    planning: str
    action: Action
    fallback: bool = False
    llm_ms: float = 0.0
    # The part of the instruction the policy was following (reflection states its lessons in these terms).
    sub_goal: str | None = None
    # The LLM tokens this step spent (scene description and decision, repair rounds included).
    usage: TokenUsage = Field(default_factory=TokenUsage)
