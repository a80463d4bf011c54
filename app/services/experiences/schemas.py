"""Bodies of the experience curation endpoints."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app.core.experience import DecisionRecord, Experience, ExperienceStatus, RevisedDecision, SceneRecord
from app.core.lessons import Lesson
from app.core.observation import MAX_TEXT

Landmarks = list[str]


def _check_landmarks(value: list[str] | None) -> list[str] | None:
    if value is None:
        return None
    if len(value) > 50:
        raise ValueError("at most 50 landmarks are allowed")
    cleaned = [lm.strip() for lm in value]
    if any(not lm or len(lm) > 200 for lm in cleaned):
        raise ValueError("each landmark must be 1 to 200 characters")
    return cleaned


def _check_actions(revised: RevisedDecision | None, decisions: list[DecisionRecord] | None) -> None:
    actions = [revised.action] if revised is not None else []
    actions += [d.action for d in decisions or []]
    for action in actions:
        if action.type == "move" and not action.viewpoint_id:
            raise ValueError("a move action must name its viewpoint_id")


def _check_outcome(value: dict[str, float] | None) -> dict[str, float] | None:
    if value is not None and not all(math.isfinite(v) for v in value.values()):
        raise ValueError("outcome values must be finite numbers")
    return value


class ExperienceCreate(BaseModel):
    """POST /v1/experiences: an experience written by hand (`id` optional)."""

    model_config = ConfigDict(extra="ignore")

    id: str | None = Field(default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")
    landmarks: Landmarks = Field(default_factory=list)
    instruction: str = Field(min_length=1, max_length=MAX_TEXT)
    scenes: list[SceneRecord] = Field(default_factory=list, max_length=200)
    decisions: list[DecisionRecord] = Field(default_factory=list, max_length=200)
    revised: RevisedDecision | None = None
    outcome: dict[str, float] | None = None
    lessons: list[Lesson] = Field(default_factory=list, max_length=500)
    source_session_id: str | None = Field(default=None, max_length=40)
    environment_id: str | None = Field(default=None, max_length=200)
    status: ExperienceStatus = "active"
    metadata: dict[str, Any] = Field(default_factory=dict)

    _landmarks = field_validator("landmarks")(_check_landmarks)
    _outcome = field_validator("outcome")(_check_outcome)

    @model_validator(mode="after")
    def _actions(self) -> ExperienceCreate:
        _check_actions(self.revised, self.decisions)
        if not self.instruction.strip():
            raise ValueError("the instruction must not be empty")
        return self


class ExperienceImport(ExperienceCreate):
    """One line of POST /v1/experiences/import: an exported experience (the public body plus its id, version and
    timestamps), held to the same limits as a created one so a bad line is a 422 naming it, never a database
    error."""

    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")
    version: int = Field(default=1, ge=1, le=2**31 - 1)
    created_at: datetime | None = None
    updated_at: datetime | None = None


class ExperiencePatch(BaseModel):
    """PATCH /v1/experiences/{id}: only the fields sent change; `version`, when sent, must be the current one."""

    model_config = ConfigDict(extra="forbid")

    landmarks: Landmarks | None = None
    instruction: str | None = Field(default=None, min_length=1, max_length=MAX_TEXT)
    scenes: list[SceneRecord] | None = Field(default=None, max_length=200)
    decisions: list[DecisionRecord] | None = Field(default=None, max_length=200)
    revised: RevisedDecision | None = None
    outcome: dict[str, float] | None = None
    lessons: list[Lesson] | None = Field(default=None, max_length=500)
    environment_id: str | None = Field(default=None, max_length=200)
    status: ExperienceStatus | None = None
    metadata: dict[str, Any] | None = None
    version: int | None = Field(default=None, ge=1)

    _landmarks = field_validator("landmarks")(_check_landmarks)
    _outcome = field_validator("outcome")(_check_outcome)

    @model_validator(mode="after")
    def _actions(self) -> ExperiencePatch:
        _check_actions(self.revised, self.decisions)
        for name in ("landmarks", "instruction", "scenes", "decisions", "lessons", "status", "metadata"):
            if name in self.model_fields_set and getattr(self, name) is None:
                raise ValueError(f"{name} cannot be null")
        return self


class SearchIn(BaseModel):
    """POST /v1/experiences/search: landmarks are extracted from `query` when not given."""

    query: str = Field(default="", max_length=MAX_TEXT)
    landmarks: Landmarks | None = None
    k: int = Field(default=5, ge=1, le=50)

    _landmarks = field_validator("landmarks")(_check_landmarks)

    @model_validator(mode="after")
    def _something(self) -> SearchIn:
        if not self.query.strip() and not self.landmarks:
            raise ValueError("give a query or landmarks to search for")
        return self


class SearchHit(BaseModel):
    experience: Experience
    similarity: float


class HistoryEntry(BaseModel):
    """One change: who did what, when, and the experience right after it (before it, for a delete)."""

    id: int
    experience_id: str
    version: int
    action: Literal["created", "updated", "status", "deleted", "imported"]
    actor: str
    at: datetime
    changes: dict[str, Any]
    snapshot: dict[str, Any] | None


class ImportResult(BaseModel):
    created: int
    updated: int
    skipped: int
