"""Lesson index records: what every LessonIndex stores per lesson (id, goal vector, which experience, where from)
and how a stored record becomes a LessonHit."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.core.experience import Experience
from app.core.lessons import KEY_PARTS, Lesson, LessonKind
from app.core.ports import LessonHit
from app.core.stopping import STATE_SCALES

KINDS: tuple[LessonKind, ...] = ("move", "stop", "option", "stop_state")
# Text keys are compared by cosine; a stop-state judgment's scaled state by (squared) Euclidean distance, its
# similarity the distance negated, so nearer is larger for every kind.
EUCLIDEAN_KINDS: tuple[LessonKind, ...] = ("stop_state",)


def key_dimension(kind: LessonKind, embedding_dimension: int) -> int:
    """How wide the keys of `kind` are: KEY_PARTS embeddings side by side, or the stop state's numbers."""
    if kind in EUCLIDEAN_KINDS:
        return len(STATE_SCALES)
    return embedding_dimension * KEY_PARTS[kind]


def lesson_records(
    experiences: Sequence[Experience], vectors: Sequence[Sequence[np.ndarray]]
) -> dict[LessonKind, list[tuple[str, Lesson, np.ndarray, dict[str, str | float]]]]:
    """(id, lesson, key vector, metadata) of every lesson of the active experiences, by kind."""
    records: dict[LessonKind, list[tuple[str, Lesson, np.ndarray, dict[str, str | float]]]] = {
        k: [] for k in KINDS
    }
    for exp, vecs in zip(experiences, vectors, strict=True):
        if exp.status != "active":
            continue
        if len(vecs) != len(exp.lessons):
            raise ValueError(f"experience {exp.id} has {len(exp.lessons)} lessons but {len(vecs)} vectors")
        meta: dict[str, str | float] = {"experience_id": exp.id, "version": exp.version}
        if exp.environment_id:
            meta["environment_id"] = exp.environment_id
        path = exp.metadata.get("path_id")
        if path is not None:
            meta["path_id"] = str(path)
        for i, (lesson, vec) in enumerate(zip(exp.lessons, vecs, strict=True)):
            records[lesson.kind].append(
                (record_id(exp, i, lesson), lesson, vec, {**meta, "trust": lesson.trust})
            )
    return records


def record_id(experience: Experience, position: int, lesson: Lesson) -> str:
    """The index id of an experience's `position`-th lesson, ending in a digest of the lesson and where it came
    from: an id always stands for the same record, so an index may keep what it fetched for it."""
    where = f"{experience.environment_id}\n{experience.metadata.get('path_id')}\n{lesson.model_dump_json()}"
    return f"{experience.id}:{position}:{hashlib.blake2b(where.encode(), digest_size=8).hexdigest()}"


def lesson_entries(metadatas: Sequence[dict[str, Any] | None]) -> dict[str, tuple[int, int]]:
    """(lessons, experience version) by experience id, from the metadata of indexed lesson records (version 0
    for records written before they carried one): what `sevln reindex --check` compares with SQL."""
    out: dict[str, tuple[int, int]] = {}
    for meta in metadatas:
        m = meta or {}
        eid = str(m.get("experience_id", ""))
        count, _ = out.get(eid, (0, 0))
        out[eid] = (count + 1, int(m.get("version", 0) or 0))
    return out


def hit_of(document: str, metadata: dict[str, Any], similarity: float) -> LessonHit:
    path = metadata.get("path_id")
    env = metadata.get("environment_id")
    return LessonHit(
        lesson=Lesson.model_validate_json(document),
        similarity=similarity,
        experience_id=str(metadata.get("experience_id", "")),
        environment_id=None if env is None else str(env),
        path_id=None if path is None else str(path),
    )
