"""The small protocols through which the method reaches the outside world (LLM, embedder, experience index)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from app.core.decision import TokenUsage
from app.core.experience import Experience
from app.core.lessons import Lesson, LessonKind


@runtime_checkable
class Embedder(Protocol):
    """Sentence embeddings, L2-normalised rows (so a dot product is the cosine similarity)."""

    model_name: str
    dimension: int

    def embed(self, texts: Sequence[str]) -> np.ndarray: ...

    def embed_bulk(self, texts: Sequence[str]) -> np.ndarray:
        """The same vectors for bulk work (imports, re-indexing): never ahead of `embed`'s callers, and never
        filling the cache that robots' steps rely on."""
        ...


@runtime_checkable
class ExperienceIndex(Protocol):
    """A vector index over the *active* experiences (upserting another status removes it from the index).

    Implementations: in-memory (tests, bench) and Chroma. SQL keeps every experience; the index only what is
    retrievable, so a query needs no status filter."""

    def upsert(self, experiences: Sequence[Experience], vectors: np.ndarray) -> None: ...

    def query(self, vector: np.ndarray, k: int) -> list[tuple[Experience, float]]:
        """Top-k *active* experiences by cosine similarity, best first."""
        ...

    def delete(self, ids: Sequence[str]) -> None: ...

    def count(self) -> int: ...


@dataclass(frozen=True)
class ImagePart:
    """An image for a vision-capable model: base64 data (no prefix) or a data:image URL (never a URL to fetch)."""

    data: str


@dataclass
class ChatMessage:
    """One chat message; content may carry images for a vision model."""

    role: Literal["system", "user", "assistant"]
    text: str
    images: list[ImagePart] = field(default_factory=list)


class StoreUnavailable(RuntimeError):
    """A shared store (the Chroma server, Redis) cannot be reached right now; the caller degrades or retries."""


class LLMError(RuntimeError):
    """The LLM could not be reached or answered with an error after retries."""


class LLMTimeout(LLMError):
    """The LLM did not answer in time."""


@dataclass(frozen=True)
class Completion:
    """One chat completion: the assistant's text and what the call cost (``usage``: one call; tokens are 0
    when the server reports none)."""

    text: str
    usage: TokenUsage = field(default_factory=lambda: TokenUsage(calls=1))


def as_completion(value: Completion | str) -> Completion:
    """A ChatModel's answer as a Completion; a bare string (a ChatModel written before usage was reported)
    counts as one call whose tokens are unknown (0)."""
    return value if isinstance(value, Completion) else Completion(str(value))


# Where the agent reports the usage of each LLM call, by kind: "decide", "landmarks", "describe", "reflect".
UsageSink = Callable[[str, TokenUsage], None]


@runtime_checkable
class ChatModel(Protocol):
    """An OpenAI-compatible chat model. Returns the assistant's text with the call's token usage."""

    model: str
    supports_vision: bool

    async def complete(
        self,
        messages: Sequence[ChatMessage],
        *,
        json_schema: dict[str, Any] | None = None,
        max_tokens: int = 512,
        temperature: float = 0.0,
    ) -> Completion: ...


@dataclass(frozen=True)
class LessonHit:
    """A lesson found for a query, with the similarity of its goal to the query and where it came from (the
    experience that holds it, its environment and, where the source recorded one, its reference path).
    `looks`: the embeddings of the lesson's look texts (LOOK_PARTS rows), where the index was given them."""

    lesson: Lesson
    similarity: float
    experience_id: str
    environment_id: str | None = None
    path_id: str | None = None
    looks: np.ndarray | None = field(default=None, compare=False, repr=False)


# Index vectors of experiences' lessons: per experience, one per lesson (`record_vector`: its key, or its key and
# look vectors).
LessonVectors = Sequence[Sequence[np.ndarray]]


@runtime_checkable
class LessonIndex(Protocol):
    """A vector index over the lessons of the *active* experiences, keyed by the embedding of each lesson's key
    texts (`Lesson.key_texts`, side by side), one collection per lesson kind. Blocking: call it from a worker
    thread."""

    def upsert(
        self, experiences: Sequence[Experience], vectors: LessonVectors, *, fresh: bool = False
    ) -> None:
        """Replace the indexed lessons of these experiences (`vectors[i]`: one vector per lesson of
        experiences[i], its key alone or its key and look vectors, `record_vector`); an experience that is not
        active, or has no lessons, leaves none behind. `fresh`: the caller knows none of them has lessons
        indexed (just created), so nothing is looked for to remove; writing the same lessons twice keeps one."""
        ...

    def query(self, vectors: np.ndarray, k: int, kind: LessonKind) -> list[list[LessonHit]]:
        """For each query vector, the top-k lessons of `kind` by cosine similarity of their key, best first.
        ValueError for the stop-state judgments: they are read whole (`lessons_of`), never searched."""
        ...

    def delete(self, experience_ids: Sequence[str]) -> None: ...

    def count(self) -> int: ...

    def kind_count(self, kind: LessonKind) -> int:
        """How many lessons of `kind` are indexed (a round trip or two: the retriever keeps the answer between
        changes)."""
        ...

    def lessons_of(self, kind: LessonKind) -> list[LessonHit]:
        """Every indexed lesson of `kind` (similarity 0), for what is learnt from all of them at once."""
        ...
