"""When to stop, learned from other episodes: what the built-in policy knew at each place (its stop state) and
whether that place, and the one it moved on to, was the destination.

A stop state holds no caption and no id (moves made, the instruction's shape, how much the place read like the
final target, ...), so a judged state from one building means the same in another. From the judged states of
its store the policy learns, as a small model, how much likelier the place is to be the destination than the
next one (a one-step look-ahead), and stops where stopping is the better bet. docs/self-evolution.md says how it
was chosen and what it achieves.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.core.lessons import Lesson

log = logging.getLogger(__name__)

# The numbers a stop-state judgment is indexed by, each divided by its scale (about one standard deviation in
# judged states of r2r:train): the index is the judgments' store (SQL keeps the record), the model reads them all.
STATE_SCALES: dict[str, float] = {"moves": 4.0, "words": 12.0, "final_sim": 0.15}
# Where the built-in policy keeps, in the session's policy state, each step's stop state, and where it would have
# moved at the place it stopped at (so that reflection can judge the next place of a stop too: without it, the
# judged states at which the policy stopped say nothing about walking on, and the look-ahead learns "next" only
# from the states where it already walked on).
STATE_POLICY_KEY = "stop_states"
NEXT_POLICY_KEY = "stop_next"
# Where a simulator that looked past the stop (app/sim/runner.py) leaves, by step index, the stop state the policy
# had at each place beyond it, the place ("at") and where it walked on to ("next"), for reflection to judge.
BEYOND_POLICY_KEY = "stop_beyond"


# What the built-in policy knows at a place when it decides whether to stop (all of it its own computation, no
# caption or id): moves made; the instruction's sub-instructions, the one being followed and whether it is the
# last; how much the place reads like the final target, the most any earlier place did, and the most any option
# ahead does; the instruction's length in words; metres walked; how much the place reads like the target being
# followed; options listed; visits to the place. A judged state lacking one (an older store) leaves it missing.
STOP_FEATURES = (
    "moves",
    "n_subs",
    "index",
    "last",
    "final_sim",
    "prev_max_final",
    "ahead_final",
    "words",
    "walked",
    "sub_sim",
    "n_cands",
    "visits",
)


def stop_state(
    *,
    moves: int,
    n_subs: int,
    index: int,
    final_sim: float,
    prev_max_final: float,
    ahead_final: float,
    instruction: str,
    walked: float,
    sub_sim: float,
    n_cands: int,
    visits: int,
) -> dict[str, float]:
    """The stop state (STOP_FEATURES) of one step, rounded to 4 decimals."""
    values = {
        "moves": moves,
        "n_subs": n_subs,
        "index": index,
        "last": float(index == n_subs - 1),
        "final_sim": final_sim,
        "prev_max_final": prev_max_final,
        "ahead_final": ahead_final,
        "words": len(instruction.split()),
        "walked": walked,
        "sub_sim": sub_sim,
        "n_cands": n_cands,
        "visits": visits,
    }
    return {name: round(float(v), 4) for name, v in values.items()}


def state_key(state: Mapping[str, float]) -> np.ndarray:
    """The scaled vector a stop-state judgment is indexed by (a name the state lacks counts as 0)."""
    return np.array([float(state.get(name, 0.0)) / scale for name, scale in STATE_SCALES.items()])


def state_row(state: Mapping[str, float]) -> np.ndarray:
    """A state as the model reads it: STOP_FEATURES in order, NaN where the state lacks one."""
    return np.array([float(state.get(name, math.nan)) for name in STOP_FEATURES])


@dataclass(frozen=True)
class StopEstimate:
    """What the judged states say about stopping here: the predicted chance that this place is the destination
    less the chance that the next one is (`advantage`), from a model of `rows` judged states."""

    advantage: float
    rows: int

    @property
    def stop(self) -> bool:
        return self.advantage >= 0.0


def stop_regressor(min_samples_leaf: int = 200) -> Any:
    """The trees the stop model is fitted with (chosen on r2r:train by building; research/stop_study.py gb): 150
    rounds of 8 leaves, at least `min_samples_leaf` judgments a leaf, seed 0."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    return HistGradientBoostingRegressor(
        max_iter=150,
        learning_rate=0.05,
        max_leaf_nodes=8,
        min_samples_leaf=min_samples_leaf,
        random_state=0,
    )


class StopModel:
    """A one-step look-ahead learned from judged stop states: gradient-boosted trees (scikit-learn) regress
    "this place was the destination" minus "the next place was" on the state, each judgment weighted by its
    trust. Fitted once per store version, it answers a step in well under a millisecond; the same rows in the
    same order give the same model."""

    def __init__(self, regressor: Any, rows: int, unknown: np.ndarray) -> None:
        self.regressor = regressor
        self.rows = rows
        self.unknown = unknown  # features no judged state had (an older store's): read as 0, not learnt from
        self._trees: FlatTrees | None = None
        try:
            self._trees = FlatTrees(regressor)
        # A scikit-learn that keeps its trees some other way: predict with it, as before.
        except (AttributeError, KeyError, TypeError, ValueError):
            log.warning(
                "stop model: predicting with scikit-learn (its trees could not be read)", exc_info=True
            )

    @classmethod
    def fit(cls, lessons: Sequence[Lesson], min_rows: int) -> StopModel | None:
        """The model of the stop-state judgments among `lessons` whose next place was judged; None with fewer
        than `min_rows` (a small store's model is worse than the policy's own rule: docs/self-evolution.md)."""
        judged = [
            ls
            for ls in lessons
            if ls.kind == "stop_state" and ls.verdict is not None and ls.next_verdict is not None
        ]
        if len(judged) < max(min_rows, 1):
            return None
        x = np.array([state_row(ls.state) for ls in judged])
        unknown = np.isnan(x).all(axis=0)
        x[:, unknown] = 0.0
        here = np.array([ls.verdict == "stop_here" for ls in judged], dtype=float)
        nxt = np.array([ls.next_verdict == "stop_here" for ls in judged], dtype=float)
        regressor = stop_regressor()
        regressor.fit(x, here - nxt, sample_weight=np.array([ls.trust for ls in judged], dtype=float))
        return cls(regressor, len(judged), unknown)

    def estimate(self, state: Mapping[str, float]) -> StopEstimate:
        row = state_row(state)
        row[self.unknown] = 0.0
        if self._trees is not None:
            advantage = self._trees.predict(row.tolist())
        else:
            advantage = float(self.regressor.predict(row[None, :])[0])
        return StopEstimate(advantage=advantage, rows=self.rows)


class FlatTrees:
    """A fitted HistGradientBoostingRegressor's trees as lists, walked for one row in Python: the same
    comparisons and the same sum in the same order as its `predict` (bit for bit, tests/core/test_stopping.py),
    without the OpenMP region `predict` opens for every tree, which made a step's estimate (~80 trees) cost
    several times more, and most beside torch's own threads (docs/self-evolution.md).
    Reads the regressor's fitted trees (`_predictors`, its private attribute); where they are not there as
    expected, StopModel predicts with scikit-learn."""

    def __init__(self, regressor: Any) -> None:
        baseline = np.asarray(regressor._baseline_prediction, dtype=np.float64).ravel()
        if baseline.shape != (1,):
            raise ValueError("a stop model predicts one number")
        self.baseline = float(baseline[0])
        self.trees: list[
            tuple[list[int], list[float], list[bool], list[int], list[int], list[bool], list[float]]
        ]
        self.trees = []
        for (predictor,) in regressor._predictors:
            nodes = predictor.nodes
            if np.asarray(nodes["is_categorical"]).any():
                raise ValueError("a categorical split")
            self.trees.append(
                (
                    nodes["feature_idx"].tolist(),
                    nodes["num_threshold"].astype(np.float64).tolist(),
                    nodes["missing_go_to_left"].astype(bool).tolist(),
                    nodes["left"].tolist(),
                    nodes["right"].tolist(),
                    nodes["is_leaf"].astype(bool).tolist(),
                    nodes["value"].astype(np.float64).tolist(),
                )
            )

    def predict(self, row: Sequence[float]) -> float:
        """The regression for one row of floats (NaN for a missing feature, sent the way its split learnt)."""
        raw = 0.0 + self.baseline
        for feature, threshold, missing_left, left, right, leaf, value in self.trees:
            node = 0
            while not leaf[node]:
                x = row[feature[node]]
                if x != x:  # NaN
                    node = left[node] if missing_left[node] else right[node]
                elif x <= threshold[node]:
                    node = left[node]
                else:
                    node = right[node]
            raw += value[node]
        return raw
