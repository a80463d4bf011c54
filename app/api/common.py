"""Shared schema pieces: the wire action, paging."""

from __future__ import annotations

from typing import Annotated, Generic, Literal, TypeVar

from pydantic import BaseModel, Field

from app.core.decision import Action

T = TypeVar("T")


class MoveAction(BaseModel):
    type: Literal["move"]
    viewpoint_id: str


class StopAction(BaseModel):
    type: Literal["stop"]


WireAction = Annotated[MoveAction | StopAction, Field(discriminator="type")]


def wire_action(action: Action) -> MoveAction | StopAction:
    if action.type == "stop":
        return StopAction(type="stop")
    return MoveAction(type="move", viewpoint_id=str(action.viewpoint_id))


class Page(BaseModel, Generic[T]):
    """One page of a list; pass `next_cursor` as `cursor` to get the next (null at the end)."""

    items: list[T]
    next_cursor: str | None = None
