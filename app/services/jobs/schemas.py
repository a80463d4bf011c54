"""Body of GET /v1/jobs/{id}."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel


class JobOut(BaseModel):
    """`result.experience_ids` is empty until the job is done (and stays empty when nothing was learnt)."""

    id: str
    kind: Literal["reflection"]
    status: Literal["queued", "running", "done", "failed"]
    attempts: int
    result: dict[str, Any]
    error: str | None
    session_id: str | None = None
    max_attempts: int = 1
    created_at: datetime | None = None
    updated_at: datetime | None = None
    finished_at: datetime | None = None
