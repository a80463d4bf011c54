"""Stop states: judged exactly by the nearest states, the look-ahead between here and the next place."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.core.lessons import Lesson
from app.core.stopping import StopStates, state_key, stop_state


def _judged(moves: float, verdict: str, after: str | None, trust: float = 1.0) -> Lesson:
    return Lesson(
        kind="stop_state",
        goal="the door",
        step_index=0,
        state={"moves": moves, "words": 24.0, "final_sim": 0.3},
        verdict=verdict,  # type: ignore[arg-type]
        next_verdict=after,  # type: ignore[arg-type]
        trust=trust,
    )


def test_the_state_is_what_the_policy_knows_scaled_alike() -> None:
    state = stop_state(4, "Walk past the sofa and stop at the door.", 0.41234)
    assert state == {"moves": 4.0, "words": 9.0, "final_sim": 0.4123}
    assert state_key(state) == pytest.approx([1.0, 0.75, 0.4123 / 0.15])


def test_the_nearest_states_decide_and_weaker_trust_counts_less() -> None:
    rows = StopStates(
        [
            _judged(5, "stop_here", "go_on"),
            _judged(5, "go_on", "go_on"),
            _judged(5, "go_on", "stop_here", 0.4),
        ]
        + [_judged(12, "stop_here", None)] * 5  # far away: not among the 3 nearest
    )
    est = rows.estimate({"moves": 5.0, "words": 24.0, "final_sim": 0.3}, 3)
    assert est is not None and est.rows == 3
    assert est.here == pytest.approx(1 / 2.4) and est.next == pytest.approx(0.4 / 2.4) and est.stop
    assert rows.estimate({"moves": 5.0, "words": 24.0, "final_sim": 0.3}, 9) is None  # fewer than asked
    # the 4 nearest reach 7 moves away (49/16 in scaled units): not like this state, within a radius of 1
    assert rows.estimate({"moves": 5.0, "words": 24.0, "final_sim": 0.3}, 4, radius=1.0) is None
    assert rows.estimate({"moves": 5.0, "words": 24.0, "final_sim": 0.3}, 3, radius=1.0) is not None


def test_states_that_never_moved_on_cannot_say_what_lies_ahead() -> None:
    rows = StopStates([_judged(5, "stop_here", None)] * 4)
    assert rows.estimate({"moves": 5.0, "words": 24.0, "final_sim": 0.3}, 4) is None


def test_only_a_stop_state_judgment_carries_a_state() -> None:
    with pytest.raises(ValidationError):
        Lesson(kind="stop", goal="g", step_index=0, state={"moves": 1.0}, verdict="go_on")
    with pytest.raises(ValidationError):
        Lesson(kind="stop_state", goal="g", step_index=0, verdict="go_on")  # no state
    with pytest.raises(ValidationError):
        Lesson(kind="stop_state", goal="g", step_index=0, state={"moves": float("inf")}, verdict="go_on")
