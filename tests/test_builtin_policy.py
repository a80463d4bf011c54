"""BuiltinPolicy: deterministic scoring by text, direction cues, stairs, novelty and retrieved experience."""

from __future__ import annotations

import math
from collections.abc import Sequence

import pytest

from app.core.builtin_policy import BuiltinPolicy
from app.core.decision import Action, Decision
from app.core.experience import DecisionRecord, Experience, RevisedDecision, SceneRecord
from app.core.instruction import split_instruction
from app.core.landmarks import LandmarkMatcher
from app.core.observation import Candidate, Observation, View
from app.core.perception import scene_description
from app.core.policy import DecisionContext, Policy
from app.core.topological_map import VerbalTopologicalMap

BLUE = "a doorway into the blue room"
GREEN = "a doorway into the green room"
INSTRUCTION = "Walk forward through the hallway. Stop next to the piano."


@pytest.fixture(scope="module")
def policy(embedder) -> BuiltinPolicy:
    return BuiltinPolicy(embedder)


def _hall(viewpoint_id: str = "here") -> Observation:
    """Two doorways symmetric about the agent's heading; only their colour words differ."""
    return Observation(
        viewpoint_id=viewpoint_id,
        heading=0.0,
        description="a hallway with two doorways",
        views=[View(heading=0.0, text="a hallway with a framed painting")],
        candidates=[
            Candidate(viewpoint_id="blue", heading=0.5, distance=2.0, text=BLUE),
            Candidate(viewpoint_id="green", heading=-0.5, distance=2.0, text=GREEN),
        ],
    )


def _previous() -> tuple[Observation, Decision]:
    """A step already taken (a move from 'entry' to 'here'), so the policy has made one move."""
    obs = Observation(
        viewpoint_id="entry",
        heading=0.0,
        description="an entryway with a coat rack",
        candidates=[Candidate(viewpoint_id="here", heading=0.0, distance=2.0, text="a hallway")],
    )
    dec = Decision(step_index=0, viewpoint_id="entry", thinking="t", planning="p", action=Action.move("here"))
    return obs, dec


def _ctx(
    obs: Observation,
    instruction: str = INSTRUCTION,
    *,
    experiences: Sequence[tuple[Experience, float]] = (),
    prev: Sequence[tuple[Observation, Decision]] = (),
    max_steps: int = 15,
) -> DecisionContext:
    vmap = VerbalTopologicalMap()
    for o, d in prev:
        vmap.observe(o, scene_description(o))
        vmap.record(d)
    vmap.observe(obs, scene_description(obs))
    return DecisionContext(
        step_index=len(prev),
        instruction=instruction,
        landmarks=LandmarkMatcher().extract(instruction),
        observation=obs,
        map=vmap,
        experiences=list(experiences),
        max_steps=max_steps,
    )


def _corrected_toward(scene: str, correct: str, wrong: str, step: int = 0) -> Experience:
    """A past episode that went toward `wrong` in a place described by `scene`, corrected toward `correct`."""
    return Experience(
        id="exp_corrected",
        landmarks=["hallway", "piano"],
        instruction=INSTRUCTION,
        scenes=[SceneRecord(step_index=step, viewpoint_id="old", description=scene)],
        decisions=[
            DecisionRecord(
                step_index=step,
                viewpoint_id="old",
                thinking="t",
                planning="p",
                action=Action.move("old_wrong"),
                chosen_text=wrong,
            )
        ],
        revised=RevisedDecision(
            step_index=step,
            thinking="The route continued through the other doorway.",
            planning="Take the other doorway.",
            action=Action.move("old_right"),
            reason="it moved away from the goal",
            wrong_text=wrong,
            correct_text=correct,
        ),
        outcome={"sr": 0.0, "ne": 7.0},
    )


def test_is_a_policy(policy: BuiltinPolicy) -> None:
    assert isinstance(policy, Policy)
    assert policy.name == "builtin"


async def test_decision_names_the_step_and_explains_itself(policy: BuiltinPolicy) -> None:
    ctx = _ctx(_hall())
    dec = await policy.decide(ctx)
    assert dec.step_index == 0 and dec.viewpoint_id == "here"
    assert dec.action.type == "move" and dec.action.viewpoint_id in {"blue", "green"}
    first = split_instruction(INSTRUCTION)[0].text
    assert f"'{first}'" in dec.thinking
    assert first in dec.planning
    assert "Stop next to the piano." in dec.planning  # what comes after the current sub-instruction
    assert "Past experience" not in dec.thinking
    assert ctx.policy_state.get("sub_index") == 0  # progress kept for the next step


def test_same_context_same_decision(policy: BuiltinPolicy) -> None:
    a = policy.decide_sync(_ctx(_hall()))
    b = policy.decide_sync(_ctx(_hall()))
    assert a == b


def test_corrected_experience_in_identical_scene_flips_the_choice(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    assert baseline.action.type == "move"
    chosen = baseline.action.viewpoint_id
    other, other_text, chosen_text = ("green", GREEN, BLUE) if chosen == "blue" else ("blue", BLUE, GREEN)
    exp = _corrected_toward(scene_description(obs), correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == Action.move(other)
    assert "Past experience" in dec.thinking
    assert "a corrected decision" in dec.thinking and other_text in dec.thinking
    assert "experience" in dec.thinking  # the score breakdown names the experience vote


@pytest.mark.parametrize("target", ["blue", "green"])
def test_correction_wins_in_either_direction(policy: BuiltinPolicy, target: str) -> None:
    obs = _hall()
    correct, wrong = (BLUE, GREEN) if target == "blue" else (GREEN, BLUE)
    exp = _corrected_toward(scene_description(obs), correct=correct, wrong=wrong)
    assert policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)])).action == Action.move(target)


def test_experience_with_no_landmark_similarity_is_not_claimed(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    other_text, chosen_text = (GREEN, BLUE) if baseline.action.viewpoint_id == "blue" else (BLUE, GREEN)
    exp = _corrected_toward(scene_description(obs), correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.0)]))
    assert dec.action == baseline.action  # a zero-trust experience has no weight ...
    assert "Past experience" not in dec.thinking  # ... so the explanation must not claim it was followed


def test_experience_from_a_different_scene_is_ignored(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    chosen = baseline.action.viewpoint_id
    other_text, chosen_text = (GREEN, BLUE) if chosen == "blue" else (BLUE, GREEN)
    exp = _corrected_toward("a garage with a red car and a workbench", correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == baseline.action
    assert "Past experience" not in dec.thinking


def test_successful_experience_votes_for_what_worked(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    other, other_text = ("green", GREEN) if baseline.action.viewpoint_id == "blue" else ("blue", BLUE)
    exp = Experience(
        id="exp_ok",
        landmarks=["hallway", "piano"],
        instruction=INSTRUCTION,
        scenes=[SceneRecord(step_index=0, viewpoint_id="old", description=scene_description(obs))],
        decisions=[
            DecisionRecord(
                step_index=0,
                viewpoint_id="old",
                thinking="t",
                planning="p",
                action=Action.move("x"),
                chosen_text=other_text,
            )
        ],
        revised=None,
        outcome={"sr": 1.0, "ne": 0.5},
    )
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == Action.move(other)
    assert "a decision that worked" in dec.thinking


def test_failed_experience_without_revision_gives_no_guidance(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    other_text = GREEN if baseline.action.viewpoint_id == "blue" else BLUE
    exp = Experience(
        id="exp_failed",
        landmarks=["hallway"],
        instruction=INSTRUCTION,
        scenes=[SceneRecord(step_index=0, viewpoint_id="old", description=scene_description(obs))],
        decisions=[
            DecisionRecord(
                step_index=0,
                viewpoint_id="old",
                thinking="t",
                planning="p",
                action=Action.move("x"),
                chosen_text=other_text,
            )
        ],
        outcome={"sr": 0.0},
    )
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == baseline.action and "Past experience" not in dec.thinking


def test_corrected_stop_at_identical_scene_makes_it_stop(policy: BuiltinPolicy) -> None:
    obs = _hall()
    prev = [_previous()]
    baseline = policy.decide_sync(_ctx(obs, prev=prev))
    assert baseline.action.type == "move"  # one move in: far from the usual route length
    exp = Experience(
        id="exp_stop",
        landmarks=["hallway", "piano"],
        instruction=INSTRUCTION,
        scenes=[
            SceneRecord(step_index=0, viewpoint_id="e0", description="an entryway with a coat rack"),
            SceneRecord(step_index=1, viewpoint_id="e1", description=scene_description(obs)),
        ],
        decisions=[
            DecisionRecord(
                step_index=0, viewpoint_id="e0", thinking="t", planning="p", action=Action.move("e1")
            ),
            DecisionRecord(
                step_index=1,
                viewpoint_id="e1",
                thinking="t",
                planning="p",
                action=Action.move("e2"),
                chosen_text=BLUE,
            ),
        ],
        revised=RevisedDecision(
            step_index=1,
            thinking="The destination is here.",
            planning="Stop here.",
            action=Action.stop(),
            reason="it walked past the goal",
            wrong_text=BLUE,
        ),
        outcome={"sr": 0.0, "ne": 4.0},
    )
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)], prev=prev))
    assert dec.action == Action.stop()
    assert dec.step_index == 1
    assert "Past experience" in dec.thinking
    assert dec.planning.endswith("I stop here.")


def test_corrected_stop_is_not_applied_before_any_move(policy: BuiltinPolicy) -> None:
    obs = _hall()
    exp = Experience(
        id="exp_stop0",
        landmarks=["hallway"],
        instruction=INSTRUCTION,
        scenes=[SceneRecord(step_index=0, viewpoint_id="e0", description=scene_description(obs))],
        decisions=[
            DecisionRecord(
                step_index=0, viewpoint_id="e0", thinking="t", planning="p", action=Action.move("e1")
            )
        ],
        revised=RevisedDecision(step_index=0, thinking="t", planning="p", action=Action.stop()),
    )
    assert policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)])).action.type == "move"


def test_stops_when_there_is_nowhere_to_go(policy: BuiltinPolicy) -> None:
    obs = Observation(viewpoint_id="dead_end", description="a closet")
    dec = policy.decide_sync(_ctx(obs))
    assert dec.action == Action.stop()
    assert "nowhere to go" in dec.thinking


def test_stops_on_the_last_allowed_step(policy: BuiltinPolicy) -> None:
    dec = policy.decide_sync(_ctx(_hall(), prev=[_previous()], max_steps=2))
    assert dec.action == Action.stop()
    assert "last" in dec.thinking and "(2)" in dec.thinking


def test_stops_after_max_moves(policy: BuiltinPolicy) -> None:
    prev = []
    for i in range(policy.params.max_moves):
        o = Observation(
            viewpoint_id=f"p{i}",
            heading=0.0,
            description=f"corridor {i}",
            candidates=[Candidate(viewpoint_id=f"p{i + 1}", heading=0.0, text="a corridor")],
        )
        prev.append(
            (
                o,
                Decision(
                    step_index=i,
                    viewpoint_id=f"p{i}",
                    thinking="t",
                    planning="p",
                    action=Action.move(f"p{i + 1}"),
                ),
            )
        )
    dec = policy.decide_sync(_ctx(_hall(), prev=prev))
    assert dec.action == Action.stop()
    assert f"walked {policy.params.max_moves} moves" in dec.thinking
    # one move fewer, with the target ("piano") nowhere in view, it keeps going
    assert policy.decide_sync(_ctx(_hall(), prev=prev[:-1])).action.type == "move"


def test_turn_word_picks_the_side(policy: BuiltinPolicy) -> None:
    # identical captions left and right; the tie-break by id would pick "a_right", the turn cue must win
    obs = Observation(
        viewpoint_id="here",
        heading=1.0,
        candidates=[
            Candidate(viewpoint_id="a_right", heading=1.0 + math.pi / 2, text="a hallway"),
            Candidate(viewpoint_id="b_left", heading=1.0 - math.pi / 2, text="a hallway"),
        ],
    )
    left = policy.decide_sync(_ctx(obs, "Turn left into the hallway. Stop at the piano."))
    assert left.action == Action.move("b_left")
    right = policy.decide_sync(_ctx(obs, "Turn right into the hallway. Stop at the piano."))
    assert right.action == Action.move("a_right")


def test_stairs_cue_prefers_the_sloped_candidate(policy: BuiltinPolicy) -> None:
    obs = Observation(
        viewpoint_id="here",
        heading=0.0,
        candidates=[
            Candidate(viewpoint_id="a_flat", heading=0.3, elevation=0.0, text="a staircase"),
            Candidate(viewpoint_id="b_down", heading=-0.3, elevation=-0.4, text="a staircase"),
            Candidate(viewpoint_id="c_up", heading=-0.3, elevation=0.4, text="a staircase"),
        ],
    )
    assert policy.decide_sync(_ctx(obs, "Go up the stairs. Stop at the bed.")).action == Action.move("c_up")
    assert policy.decide_sync(_ctx(obs, "Go down the stairs. Stop at the sofa.")).action == Action.move(
        "b_down"
    )


def test_caption_matching_the_instruction_wins(policy: BuiltinPolicy) -> None:
    obs = Observation(
        viewpoint_id="here",
        heading=0.0,
        candidates=[
            Candidate(viewpoint_id="a", heading=0.4, text="a garage with a car"),
            Candidate(viewpoint_id="b", heading=-0.4, text="a kitchen with a fridge and a stove"),
        ],
    )
    dec = policy.decide_sync(_ctx(obs, "Walk into the kitchen. Stop next to the fridge."))
    assert dec.action == Action.move("b")


def test_revisiting_is_penalised(policy: BuiltinPolicy) -> None:
    # going back to 'entry' (already visited) scores the revisit penalty; the same caption elsewhere wins
    obs = Observation(
        viewpoint_id="here",
        heading=0.0,
        candidates=[
            Candidate(viewpoint_id="entry", heading=0.0, text="a hallway"),
            Candidate(viewpoint_id="zz_new", heading=0.0, text="a hallway"),
        ],
    )
    dec = policy.decide_sync(_ctx(obs, prev=[_previous()]))
    assert dec.action == Action.move("zz_new")
