"""Evaluation protocols (DESIGN §4): dataset order, and leakage-free retrieval from other paths or other scans.

Under `other-paths` an episode may not retrieve experience written for the same reference path (R2R has three
instructions per path); under `other-scans` none written in the same scan. The filter is applied *before* the
top-N cut, so an episode still gets N shots when N clean experiences exist.
"""

from __future__ import annotations

import contextvars
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from app.core.experience import Experience
from app.core.ports import ExperienceIndex
from app.sim.world import Episode
from bench.config import LeakProtocol


@dataclass(frozen=True)
class Origin:
    """Where an experience came from: its scan and reference path (None when unknown)."""

    scan: str | None
    path_id: str | None


def origin_of(exp: Experience) -> Origin:
    """The origin recorded on an experience (environment_id; metadata.path_id as the runner writes it)."""
    path = exp.metadata.get("path_id")
    return Origin(exp.environment_id, None if path is None else str(path))


def is_leak(protocol: LeakProtocol, episode: Episode, origin: Origin) -> bool:
    """True when the protocol forbids this episode from retrieving experience of this origin.

    An experience of unknown path in the episode's scan counts as a leak under `other-paths`: it cannot be shown
    to come from another path.
    """
    if protocol == "dataset-order":
        return False
    same_scan = origin.scan == episode.scan
    if protocol == "other-scans":
        return same_scan
    return same_scan and (origin.path_id is None or origin.path_id == str(episode.path_id))


Exclude = Callable[[Experience], bool]
CURRENT_EXCLUDE: contextvars.ContextVar[Exclude | None] = contextvars.ContextVar(
    "bench_exclude", default=None
)


def exclusion(protocol: LeakProtocol, episode: Episode) -> Exclude | None:
    """The predicate for one episode (None under dataset order)."""
    if protocol == "dataset-order":
        return None
    return lambda exp: is_leak(protocol, episode, origin_of(exp))


class FilteringIndex:
    """An ExperienceIndex wrapper that drops what the current episode may not see, then cuts to k.

    The predicate lives in a context variable set by the task running the episode, so concurrent episodes
    each get their own (asyncio.to_thread carries the context into the retrieval thread).
    """

    def __init__(self, inner: ExperienceIndex) -> None:
        self.inner = inner

    def upsert(self, experiences: Sequence[Experience], vectors: np.ndarray) -> None:
        self.inner.upsert(experiences, vectors)

    def delete(self, ids: Sequence[str]) -> None:
        self.inner.delete(ids)

    def count(self) -> int:
        return self.inner.count()

    def query(self, vector: np.ndarray, k: int) -> list[tuple[Experience, float]]:
        exclude = CURRENT_EXCLUDE.get()
        if exclude is None or k <= 0:
            return self.inner.query(vector, k)
        want = k + 8
        total = self.inner.count()
        while True:
            hits = self.inner.query(vector, want)
            clean = [(e, s) for e, s in hits if not exclude(e)]
            if len(clean) >= k or len(hits) < want or want >= total:
                return clean[:k]
            want *= 4
