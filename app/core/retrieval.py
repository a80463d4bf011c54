"""ExperienceRetriever: q = SBERT(l_1 ‖ … ‖ l_m), cosine top-N over the experience index."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import numpy as np

from app.core.experience import Experience, landmark_query_text
from app.core.ports import Embedder, ExperienceIndex

MAX_SHOTS = 10
# Similarities closer than this are a tie (float noise between batchings of the same text), broken by creation
# time, then id: the same store answers the same query the same way in every process, and two stores that
# grew in the same order (a run over HTTP and its in-process twin, whose ids differ) pick the same experience.
TIE_DECIMALS = 5


class ExperienceRetriever:
    """Embeds landmark strings and asks the index for the N most similar active experiences."""

    def __init__(self, embedder: Embedder, index: ExperienceIndex) -> None:
        self.embedder = embedder
        self.index = index

    def query_vector(self, landmarks: Sequence[str], instruction: str) -> np.ndarray:
        return self.embedder.embed([landmark_query_text(list(landmarks), instruction)])[0]

    def retrieve_sync(
        self, landmarks: Sequence[str], instruction: str, k: int
    ) -> list[tuple[Experience, float]]:
        """Top-k (0 ≤ k ≤ 10) active experiences with their cosine similarity, best first."""
        if not 0 <= k <= MAX_SHOTS:
            raise ValueError(f"shots must be between 0 and {MAX_SHOTS}, got {k}")
        if k == 0:
            return []
        hits = self.index.query(self.query_vector(landmarks, instruction), 2 * k + 8)
        active = [(exp, sim) for exp, sim in hits if exp.status == "active"]
        active.sort(key=lambda hit: (-round(hit[1], TIE_DECIMALS), hit[0].created_at.timestamp(), hit[0].id))
        return active[:k]

    async def retrieve(
        self, landmarks: Sequence[str], instruction: str, k: int
    ) -> list[tuple[Experience, float]]:
        """Same as retrieve_sync, off the event loop (embedding and index search are blocking)."""
        return await asyncio.to_thread(self.retrieve_sync, landmarks, instruction, k)

    def vectors(self, experiences: Sequence[Experience]) -> np.ndarray:
        """Key embeddings of experiences (their landmark text)."""
        return self.embedder.embed([e.key_text() for e in experiences])

    def add(self, experiences: Sequence[Experience]) -> None:
        """Embed and upsert experiences (same id replaces, so re-adding never duplicates)."""
        if experiences:
            self.index.upsert(list(experiences), self.vectors(experiences))
