"""ExperienceCorrector without an LLM: ground-truth revision on a small graph, and feedback revision."""

from __future__ import annotations

from app.core.corrector import ExperienceCorrector
from app.core.decision import Action
from app.core.episode import EpisodeState, Feedback
from app.core.experience import Experience, experience_id
from app.core.navgraph import NavigationGraph
from tests import factories as make

# a - b - c - d  (2 m apart on a line) and a side branch b - x
GRAPH = NavigationGraph(
    {"a": (0, 0, 0), "b": (0, 2, 0), "c": (0, 4, 0), "d": (0, 6, 0), "x": (2, 2, 0)},
    [("a", "b"), ("b", "c"), ("c", "d"), ("b", "x")],
)
TEXT = {"a": "start hall", "b": "corridor", "c": "kitchen door", "d": "kitchen", "x": "bathroom"}


def _state(moves: list[tuple[str, str | None]]) -> EpisodeState:
    """An episode on GRAPH: at each `here` every neighbour was offered, then `target` was chosen (None: stop)."""
    steps = [
        make.step(
            i,
            here,
            target,
            description=TEXT[here],
            candidates=[make.candidate_record(n, TEXT[n]) for n in GRAPH.neighbours(here)],
        )
        for i, (here, target) in enumerate(moves)
    ]
    return make.episode_state("Walk to the kitchen.", landmarks=["kitchen"], steps=steps)


def _fix(moves: list[tuple[str, str | None]]) -> Experience:
    return ExperienceCorrector().from_ground_truth(
        _state(moves),
        graph=GRAPH,
        reference_path=["a", "b", "c", "d"],
        metrics={"sr": 0.0},
        session_id="s1",
        environment_id="env",
    )


def test_wrong_turn_is_revised_to_the_shortest_path_candidate() -> None:
    exp = _fix([("a", "b"), ("b", "x"), ("x", None)])
    rev = exp.revised
    assert rev is not None and rev.step_index == 1
    assert rev.action == Action.move("c")
    assert rev.wrong_text == "bathroom" and rev.correct_text == "kitchen door"
    assert "moved away" in rev.reason
    assert exp.id == experience_id("s1", None)
    assert [d.chosen_text for d in exp.decisions] == ["corridor", "bathroom", ""]


def test_stopping_short_is_revised_to_keep_going() -> None:
    rev = _fix([("a", "b"), ("b", None)]).revised
    assert rev is not None and rev.step_index == 1 and rev.action == Action.move("c")
    assert "stopped 4.0 m" in rev.reason


def test_walking_past_the_goal_is_revised_to_stop() -> None:
    # goal d; at c (2 m away) moving on to d is fine, but turning back from d is walking past it
    rev = _fix([("a", "b"), ("b", "c"), ("c", "d"), ("d", "c"), ("c", None)]).revised
    assert rev is not None and rev.step_index == 3 and rev.action.type == "stop"
    assert "walked past" in rev.reason


def test_success_has_no_revision() -> None:
    assert _fix([("a", "b"), ("b", "c"), ("c", "d"), ("d", None)]).revised is None


def test_feedback_failure_revises_the_final_stop() -> None:
    state = _state([("a", "b"), ("b", None)])
    exp = ExperienceCorrector().from_feedback(
        state,
        feedback=Feedback(success=False, comment="one room short"),
        session_id="s2",
        environment_id=None,
    )
    assert exp is not None and exp.revised is not None
    assert exp.revised.step_index == 1 and exp.revised.action.type == "move"
    assert exp.revised.action.viewpoint_id in {"c", "x"}
    assert "one room short" in exp.revised.reason
    assert exp.outcome == {"sr": 0.0}
    ok = ExperienceCorrector().from_feedback(
        state, feedback=Feedback(success=True), session_id="s3", environment_id=None
    )
    assert ok is not None and ok.revised is None and ok.outcome == {"sr": 1.0}
