"""Stop states: what the policy knows at a place, and the look-ahead model learnt from judged ones."""

from __future__ import annotations

import math
import random

import pytest
from pydantic import ValidationError

from app.core.lessons import Lesson
from app.core.stopping import STOP_FEATURES, StopModel, state_key, state_row, stop_state


def _state(moves: float, final_sim: float, **more: float) -> dict[str, float]:
    return {"moves": moves, "words": 24.0, "final_sim": final_sim, **more}


def _judged(state: dict[str, float], verdict: str, after: str | None, trust: float = 1.0) -> Lesson:
    return Lesson(
        kind="stop_state",
        goal="the door",
        step_index=int(state["moves"]),
        state=state,
        verdict=verdict,  # type: ignore[arg-type]
        next_verdict=after,  # type: ignore[arg-type]
        trust=trust,
    )


def _episodes(n: int, seed: int = 0) -> list[Lesson]:
    """Judged walks in which the destination lies 4 moves out and reads like the target (final_sim high)."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        for moves in range(8):
            sim = 0.7 if moves == 4 else 0.2 + 0.1 * rng.random()
            out.append(
                _judged(
                    _state(float(moves), sim),
                    "stop_here" if moves == 4 else "go_on",
                    "stop_here" if moves == 3 else "go_on",
                )
            )
    return out


def test_the_state_is_what_the_policy_knows_rounded() -> None:
    state = stop_state(
        moves=4,
        n_subs=3,
        index=2,
        final_sim=0.41234,
        prev_max_final=0.5,
        ahead_final=0.2,
        instruction="Walk past the sofa and stop at the door.",
        walked=7.25,
        sub_sim=0.41234,
        n_cands=5,
        visits=1,
    )
    assert list(state) == list(STOP_FEATURES)
    assert state["words"] == 9.0 and state["last"] == 1.0 and state["final_sim"] == 0.4123
    assert state_key(state) == pytest.approx([1.0, 0.75, 0.4123 / 0.15])  # what the index is keyed by
    # a judged state from an older store lacks features: the model reads them as missing, not as zero
    row = state_row({"moves": 3.0, "words": 10.0, "final_sim": 0.2})
    assert row[0] == 3.0 and math.isnan(row[STOP_FEATURES.index("walked")])


def test_the_model_learns_to_stop_where_the_destination_was_and_walk_on_before_it() -> None:
    model = StopModel.fit(_episodes(120), min_rows=500)
    assert model is not None and model.rows == 960
    here = model.estimate(_state(4.0, 0.7))
    assert here.stop and here.advantage > 0.5
    before = model.estimate(_state(3.0, 0.25))  # the next place is the destination: walk on
    assert not before.stop and before.advantage < -0.5
    # far from it neither place was the destination: little to choose between them
    assert abs(model.estimate(_state(1.0, 0.25)).advantage) < 0.2
    # fitted again from the same judgments, it is the same model
    again = StopModel.fit(_episodes(120), min_rows=500)
    assert again is not None and again.estimate(_state(3.0, 0.25)) == before


def test_too_few_judgments_or_none_that_moved_on_give_no_model() -> None:
    assert StopModel.fit(_episodes(10), min_rows=500) is None  # 80 judgments
    unjudged_next = [_judged(_state(4.0, 0.7), "stop_here", None)] * 600  # feedback: no next place
    assert StopModel.fit(unjudged_next, min_rows=500) is None


def test_weakly_trusted_judgments_count_less() -> None:
    sure = [_judged(_state(5.0, 0.5), "go_on", "stop_here")] * 300
    weak = [_judged(_state(5.0, 0.5), "stop_here", "go_on", trust=0.4)] * 300
    model = StopModel.fit(sure + weak, min_rows=500)
    assert model is not None
    est = model.estimate(_state(5.0, 0.5))
    # trust-weighted mean of here - next: (300 * -1 + 120 * +1) / 420
    assert est.advantage == pytest.approx((-300 + 120) / 420, abs=0.05) and not est.stop


def test_only_a_stop_state_judgment_carries_a_state() -> None:
    with pytest.raises(ValidationError):
        Lesson(kind="stop", goal="g", step_index=0, state={"moves": 1.0}, verdict="go_on")
    with pytest.raises(ValidationError):
        Lesson(kind="stop_state", goal="g", step_index=0, verdict="go_on")  # no state
    with pytest.raises(ValidationError):
        Lesson(kind="stop_state", goal="g", step_index=0, state={"moves": float("inf")}, verdict="go_on")
    with pytest.raises(ValidationError):
        Lesson(
            kind="stop_state",
            goal="g",
            step_index=0,
            state={f"f{i}": 1.0 for i in range(17)},  # more numbers than a state holds
            verdict="go_on",
        )


def _noisy_judgments(n: int, seed: int) -> list[Lesson]:
    """Judged states of every feature, some missing (an older store's), with noisy verdicts: trees of many
    splits, some sending missing values left and some right."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        state = {f: round(abs(rng.gauss(3.0, 2.0)), 3) for f in STOP_FEATURES if rng.random() > 0.15}
        state.setdefault("moves", 1.0)
        here = state.get("final_sim", 0.0) + 0.3 * rng.gauss(0, 1) > 3.5
        after = state.get("moves", 0.0) + rng.gauss(0, 1) > 4.0
        out.append(_judged(state, "stop_here" if here else "go_on", "stop_here" if after else "go_on"))
    return out


def test_a_step_estimate_is_exactly_what_scikit_learn_predicts() -> None:
    """The model walks its trees itself (no OpenMP region per tree, 0.75–3.45 ms a step on two cores): the same
    number, bit for bit, as the regressor's predict, missing features included."""
    import numpy as np

    model = StopModel.fit(_noisy_judgments(6000, 1), min_rows=500)
    assert model is not None and model._trees is not None
    assert model.regressor.n_iter_ > 20  # enough trees to mean something
    rng = random.Random(2)
    missing = 0
    for _ in range(400):
        state = {f: round(rng.gauss(3.0, 2.5), 3) for f in STOP_FEATURES if rng.random() > 0.25}
        row = state_row(state)
        row[model.unknown] = 0.0
        missing += bool(np.isnan(row).any())
        assert model.estimate(state).advantage == float(model.regressor.predict(row[None, :])[0])
    assert missing > 300  # most rows miss a feature: where a split sends a missing value is checked too


def test_a_model_whose_trees_cannot_be_read_predicts_with_scikit_learn(
    caplog: pytest.LogCaptureFixture,
) -> None:
    fitted = StopModel.fit(_episodes(120), min_rows=500)
    assert fitted is not None

    class Opaque:  # a scikit-learn that keeps its trees some other way
        def __init__(self, inner: object) -> None:
            self.inner = inner

        def predict(self, x: object) -> object:
            return self.inner.predict(x)  # type: ignore[attr-defined]

    with caplog.at_level("WARNING", logger="app.core.stopping"):
        model = StopModel(Opaque(fitted.regressor), fitted.rows, fitted.unknown)
    assert model._trees is None and "predicting with scikit-learn" in caplog.text
    assert model.estimate(_state(4.0, 0.7)) == fitted.estimate(_state(4.0, 0.7))
