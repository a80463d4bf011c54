"""The decision triple <T, P, A> of one step."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict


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


class Decision(BaseModel):
    """Thinking, planning and action for one step, with flags the caller may want to see."""

    step_index: int
    viewpoint_id: str
    thinking: str
    planning: str
    action: Action
    fallback: bool = False
    llm_ms: float = 0.0
