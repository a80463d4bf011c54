"""An in-process experience index (numpy), for the in-process benchmark and tests; same protocol as Chroma."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.core.experience import Experience


class InMemoryExperienceIndex:
    """Exact cosine search over normalised vectors; like the Chroma index it holds only `active` experiences."""

    def __init__(self) -> None:
        self._items: dict[str, tuple[Experience, np.ndarray]] = {}
        self._matrix: np.ndarray | None = None
        self._ids: list[str] = []

    def upsert(self, experiences: Sequence[Experience], vectors: np.ndarray) -> None:
        for exp, vec in zip(experiences, vectors, strict=True):
            if exp.status == "active":
                self._items[exp.id] = (exp, np.asarray(vec, dtype=np.float32))
            else:
                self._items.pop(exp.id, None)
        self._matrix = None

    def delete(self, ids: Sequence[str]) -> None:
        for i in ids:
            self._items.pop(i, None)
        self._matrix = None

    def versions(self) -> dict[str, int]:
        """Every entry's experience version, by id."""
        return {i: exp.version for i, (exp, _) in self._items.items()}

    def count(self) -> int:
        return len(self._items)

    def query(self, vector: np.ndarray, k: int) -> list[tuple[Experience, float]]:
        if k <= 0:
            return []
        if self._matrix is None:
            self._ids = list(self._items)
            self._matrix = (
                np.stack([self._items[i][1] for i in self._ids]) if self._ids else np.zeros((0, len(vector)))
            )
        if not self._ids:
            return []
        sims = self._matrix @ np.asarray(vector, dtype=np.float32)
        top = np.argsort(-sims)[:k]
        return [(self._items[self._ids[j]][0], float(sims[j])) for j in top]
