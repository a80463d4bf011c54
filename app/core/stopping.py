"""When to stop, learned from other episodes: what the built-in policy knew at each place (its stop state) and
whether that place, and the one it moved on to, was the destination.

A stop state holds no caption and no id (moves made, the instruction's length in words, how much the place read
like the final target), so a judged state from one building means the same in another. At a place the policy
compares, over the judged states nearest its own, how often the place was the destination with how often the
next one was: it stops where stopping was the better bet (a one-step look-ahead). docs/self-evolution.md says
how it was chosen and what it achieves.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from app.core.lessons import Lesson

# The stop state's numbers and the scale each is divided by before distances are taken (about one standard
# deviation of each in judged states of r2r:train), so that a move, 12 words and 0.15 of cosine count alike.
STATE_SCALES: dict[str, float] = {"moves": 4.0, "words": 12.0, "final_sim": 0.15}
# Where the built-in policy keeps, in the session's policy state, each step's stop state, and where it would have
# moved at the place it stopped at (so that reflection can judge the next place of a stop too: without it, the
# judged states at which the policy stopped say nothing about walking on, and the look-ahead learns "next" only
# from the states where it already walked on).
STATE_POLICY_KEY = "stop_states"
NEXT_POLICY_KEY = "stop_next"


def stop_state(moves: int, instruction: str, final_sim: float) -> dict[str, float]:
    """What the built-in policy knows at a place when it decides whether to stop."""
    return {"moves": float(moves), "words": float(len(instruction.split())), "final_sim": round(final_sim, 4)}


def state_key(state: Mapping[str, float]) -> np.ndarray:
    """The scaled vector distances are taken on (a name the state lacks counts as 0)."""
    return np.array([float(state.get(name, 0.0)) / scale for name, scale in STATE_SCALES.items()])


@dataclass(frozen=True)
class StopEstimate:
    """Over the `rows` judged states nearest this one: the trust-weighted share whose place was the destination
    (`here`), and the share of those that moved on whose next place was (`next`)."""

    here: float
    next: float
    rows: int

    @property
    def stop(self) -> bool:
        return self.here >= self.next


class StopStates:
    """Judged stop states (stop lessons that carry one), searched exactly: a session holds a few hundred, so a
    numpy distance per step costs microseconds and gives the same answer every time."""

    def __init__(self, lessons: Sequence[Lesson]) -> None:
        judged = [ls for ls in lessons if ls.kind == "stop_state" and ls.verdict is not None]
        self.keys = np.array([state_key(ls.state) for ls in judged]).reshape(len(judged), len(STATE_SCALES))
        self.here = np.array([ls.verdict == "stop_here" for ls in judged], dtype=float)
        self.moved_on = np.array([ls.next_verdict is not None for ls in judged], dtype=float)
        self.next = np.array([ls.next_verdict == "stop_here" for ls in judged], dtype=float)
        self.trust = np.array([ls.trust for ls in judged], dtype=float)

    def __len__(self) -> int:
        return len(self.here)

    def estimate(self, state: Mapping[str, float], k: int, radius: float = math.inf) -> StopEstimate | None:
        """The look-ahead over the k judged states nearest `state` (ties broken by order, so deterministic);
        None when there are fewer than k, when the k-th lies farther than `radius` (squared scaled distance: a
        small store's nearest are not like this state), or when none of them moved on."""
        if k <= 0 or len(self) < k:
            return None
        dist = ((self.keys - state_key(state)) ** 2).sum(axis=1)
        near = np.argsort(dist, kind="stable")[:k]
        if float(dist[near[-1]]) > radius:
            return None
        w = self.trust[near]
        w_next = w * self.moved_on[near]
        if w.sum() <= 0.0 or w_next.sum() <= 0.0:
            return None
        here = float(w @ self.here[near] / w.sum())
        nxt = float(w_next @ self.next[near] / w_next.sum())
        return StopEstimate(here=here, next=nxt, rows=k)
