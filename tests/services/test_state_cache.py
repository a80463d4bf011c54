"""The per-process cache of each session's latest episode state: a shortcut that never answers a replay."""

from __future__ import annotations

from app.core.episode import EpisodeState
from app.services.sessions.state_cache import StateCache


def _state(status: str = "active") -> EpisodeState:
    return EpisodeState(instruction="walk to the kitchen", status=status)  # type: ignore[arg-type]


def test_only_the_next_step_of_an_active_session_is_served() -> None:
    cache = StateCache(size=4)
    cache.put("s1", 3, _state())
    assert cache.get("s1", 3) is not None
    assert cache.get("s1", 2) is None  # a replay of step 2 is answered from SQL
    cache.put("s1", 4, _state("stopped"))
    assert cache.get("s1", 4) is None  # a step after a stop: SQL says 409
    latest = cache.latest("s1")
    assert latest is not None and latest[0] == 4 and latest[1].status == "stopped"  # finish still uses it


def test_least_recently_used_sessions_are_evicted() -> None:
    cache = StateCache(size=2)
    cache.put("a", 1, _state())
    cache.put("b", 1, _state())
    assert cache.get("a", 1) is not None  # touch a: b is now the oldest
    cache.put("c", 1, _state())
    assert cache.latest("b") is None and cache.latest("a") is not None and cache.latest("c") is not None
    cache.drop("a")
    assert cache.latest("a") is None
