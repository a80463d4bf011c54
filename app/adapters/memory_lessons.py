"""An in-process LessonIndex (numpy, exact cosine), for tests and in-memory runs; same protocol as Chroma's."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.adapters.lesson_records import (
    KINDS,
    hit_of,
    hits_of,
    lesson_entries,
    lesson_records,
    lessons_in,
    refuse_whole_kind,
)
from app.core.experience import Experience
from app.core.lessons import LessonKind
from app.core.ports import LessonHit, LessonVectors


class InMemoryLessonIndex:
    """Lessons of active experiences by kind; a query is one matrix product."""

    def __init__(self, dimension: int) -> None:
        self.dimension = dimension  # of the embeddings its text keys and looks are made of
        self._rows: dict[LessonKind, dict[str, tuple[str, np.ndarray, dict[str, str | float]]]] = {
            k: {} for k in KINDS
        }
        self._matrix: dict[LessonKind, tuple[list[str], np.ndarray] | None] = {k: None for k in KINDS}

    def upsert(
        self, experiences: Sequence[Experience], vectors: LessonVectors, *, fresh: bool = False
    ) -> None:
        if not fresh:
            self.delete([e.id for e in experiences])
        for kind, rows in lesson_records(experiences, vectors, self.dimension).items():
            for rid, body, vec, meta in rows:
                self._rows[kind][rid] = (body, np.asarray(vec, dtype=np.float32), meta)
            self._matrix[kind] = None

    def query(self, vectors: np.ndarray, k: int, kind: LessonKind) -> list[list[LessonHit]]:
        refuse_whole_kind(kind)
        queries = np.asarray(vectors, dtype=np.float32)
        queries = queries.reshape(len(queries), -1) if queries.size else queries.reshape(0, 0)
        if k <= 0 or not self._rows[kind]:
            return [[] for _ in range(len(queries))]
        cached = self._matrix[kind]
        if cached is None:
            ids = list(self._rows[kind])
            cached = (ids, np.stack([self._rows[kind][i][1] for i in ids]))
            self._matrix[kind] = cached
        ids, matrix = cached
        sims = queries @ matrix.T
        out = []
        for row in sims:
            top = np.argsort(-row, kind="stable")[:k]
            out.append(
                [
                    hit_of(self._rows[kind][ids[j]][0], dict(self._rows[kind][ids[j]][2]), float(row[j]))
                    for j in top
                ]
            )
        return out

    def delete(self, experience_ids: Sequence[str]) -> None:
        drop = set(experience_ids)
        for kind in KINDS:
            gone = [rid for rid, row in self._rows[kind].items() if row[2].get("experience_id") in drop]
            for rid in gone:
                del self._rows[kind][rid]
            if gone:
                self._matrix[kind] = None

    def count(self) -> int:
        return sum(self.kind_count(kind) for kind in KINDS)

    def kind_count(self, kind: LessonKind) -> int:
        return sum(lessons_in(meta) for _, _, meta in self._rows[kind].values())

    def lessons_of(self, kind: LessonKind) -> list[LessonHit]:
        return [hit for doc, _, meta in self._rows[kind].values() for hit in hits_of(doc, dict(meta))]

    def entries(self) -> dict[str, tuple[int, int]]:
        """(lessons, experience version) by experience id (for `sevln reindex --check`)."""
        rows = [(kind, row[2]) for kind, by_id in self._rows.items() for row in by_id.values()]
        return lesson_entries([meta for _, meta in rows], [kind for kind, _ in rows])
