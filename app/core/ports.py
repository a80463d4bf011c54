"""The small protocols through which the method reaches the outside world (LLM, embedder, experience index)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from app.core.experience import Experience


@runtime_checkable
class Embedder(Protocol):
    """Sentence embeddings, L2-normalised rows (so a dot product is the cosine similarity)."""

    model_name: str
    dimension: int

    def embed(self, texts: Sequence[str]) -> np.ndarray: ...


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
    """An image for a vision-capable model: base64 data (no prefix) or an http(s)/data URL."""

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


@runtime_checkable
class ChatModel(Protocol):
    """An OpenAI-compatible chat model. Returns the assistant's text."""

    model: str
    supports_vision: bool

    async def complete(
        self,
        messages: Sequence[ChatMessage],
        *,
        json_schema: dict[str, Any] | None = None,
        max_tokens: int = 512,
        temperature: float = 0.0,
    ) -> str: ...
