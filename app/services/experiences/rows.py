"""Experience rows: SQL's copy of an experience (its body, and the columns a listing filters on), as curation and
imports write it."""

from __future__ import annotations

from typing import Any

from app.core.experience import Experience
from app.db.models import ExperienceRow, utcnow
from app.services.experiences import repository as repo


def to_experience(row: ExperienceRow) -> Experience:
    return Experience.model_validate(row.body)


def body_of(exp: Experience) -> dict[str, Any]:
    return exp.model_dump(mode="json")


def fill_row(row: ExperienceRow, exp: Experience) -> None:
    row.status = exp.status
    row.version = exp.version
    row.instruction = exp.instruction
    row.landmark_tags = repo.landmark_tags(exp.landmarks)
    row.environment_id = exp.environment_id
    row.source_session_id = exp.source_session_id
    row.body = body_of(exp)
    row.created_at = exp.created_at
    row.updated_at = exp.updated_at


def new_row(exp: Experience, fleet: str) -> ExperienceRow:
    row = ExperienceRow(fleet_id=fleet, id=exp.id)
    fill_row(row, exp)
    return row


def row_values(exp: Experience, fleet: str) -> dict[str, Any]:
    return {
        "fleet_id": fleet,
        "id": exp.id,
        "status": exp.status,
        "version": exp.version,
        "instruction": exp.instruction,
        "landmark_tags": repo.landmark_tags(exp.landmarks),
        "environment_id": exp.environment_id,
        "source_session_id": exp.source_session_id,
        "body": body_of(exp),
        "created_at": exp.created_at,
        "updated_at": exp.updated_at,
    }


def history_values(exp: Experience, actor: str, fleet: str, *, keep_status: bool = False) -> dict[str, Any]:
    body = body_of(exp)
    return {
        "fleet_id": fleet,
        "experience_id": exp.id,
        "version": exp.version,
        "action": "imported",
        "actor": actor,
        "at": utcnow(),
        "changes": {"fields": sorted(body), "import": {"keep_status": keep_status}},
        "snapshot": body,
    }
