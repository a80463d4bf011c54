"""BuiltinPolicy: deterministic scoring by text, direction cues, stairs, novelty and retrieved experience."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import pytest

from app.adapters.memory_index import InMemoryExperienceIndex
from app.adapters.memory_lessons import InMemoryLessonIndex
from app.core.builtin_policy import BuiltinPolicy
from app.core.decider import MultiStepDecider
from app.core.decision import Action, Decision
from app.core.experience import Experience, RevisedDecision
from app.core.instruction import split_instruction
from app.core.landmarks import LandmarkMatcher
from app.core.lessons import Lesson
from app.core.observation import Observation
from app.core.perception import scene_description
from app.core.policy import DecisionContext, LessonContext, Policy
from app.core.ports import LessonHit
from app.core.prompting import PromptGenerator
from app.core.retrieval import ExperienceRetriever, SessionOptionJudgments, SessionStopStates
from app.core.stopping import STOP_FEATURES
from app.core.topological_map import VerbalTopologicalMap
from tests import factories as make
from tests.scripted_llm import ScriptedLLM

BLUE = "a doorway into the blue room"
GREEN = "a doorway into the green room"
INSTRUCTION = "Walk forward through the hallway. Stop next to the piano."


@pytest.fixture(scope="module")
def policy(embedder) -> BuiltinPolicy:
    return BuiltinPolicy(embedder)


def _hall(viewpoint_id: str = "here") -> Observation:
    """Two doorways symmetric about the agent's heading; only their colour words differ."""
    return make.observation(
        viewpoint_id,
        description="a hallway with two doorways",
        views=[make.view(0.0, "a hallway with a framed painting")],
        candidates=[
            make.candidate("blue", 0.5, distance=2.0, text=BLUE),
            make.candidate("green", -0.5, distance=2.0, text=GREEN),
        ],
    )


def _previous() -> tuple[Observation, Decision]:
    """A step already taken (a move from 'entry' to 'here'), so the policy has made one move."""
    obs = make.observation(
        "entry",
        description="an entryway with a coat rack",
        candidates=[make.candidate("here", distance=2.0, text="a hallway")],
    )
    return obs, make.decision(0, "entry", "here")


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


def _past(
    scene: str,
    chosen_text: str,
    *,
    revised: RevisedDecision | None = None,
    outcome: dict[str, float] | None = None,
    id: str = "exp_past",
) -> Experience:
    """A past episode that chose the candidate captioned `chosen_text` at step 0, in a place like `scene`."""
    return make.experience(
        id,
        ["hallway", "piano"],
        INSTRUCTION,
        scenes=[make.scene(0, "old", scene)],
        decisions=[make.decision_record(0, "old", "old_choice", chosen_text=chosen_text)],
        revised=revised,
        outcome=outcome,
    )


def _corrected_toward(scene: str, correct: str, wrong: str) -> Experience:
    """A past episode that went toward `wrong` in a place described by `scene`, corrected toward `correct`."""
    fix = make.revised_decision(
        0,
        "old_right",
        thinking="The route continued through the other doorway.",
        planning="Take the other doorway.",
        reason="it moved away from the goal",
        wrong_text=wrong,
        correct_text=correct,
    )
    return _past(scene, wrong, revised=fix, outcome={"sr": 0.0, "ne": 7.0}, id="exp_corrected")


def _other_than(chosen: str | None) -> tuple[str, str, str]:
    """(the other doorway's id, its caption, the chosen doorway's caption)."""
    return ("green", GREEN, BLUE) if chosen == "blue" else ("blue", BLUE, GREEN)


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
    other, other_text, chosen_text = _other_than(baseline.action.viewpoint_id)
    exp = _corrected_toward(scene_description(obs), correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == Action.move(other)
    assert "Past experience" in dec.thinking
    assert "a corrected decision" in dec.thinking and other_text in dec.thinking
    # the score breakdown of the chosen option names a positive experience vote
    assert re.search(r"\(score -?\d+\.\d\d: [^)]*experience \+\d+\.\d\d", dec.thinking), dec.thinking


@pytest.mark.parametrize("target", ["blue", "green"])
def test_correction_wins_in_either_direction(policy: BuiltinPolicy, target: str) -> None:
    obs = _hall()
    correct, wrong = (BLUE, GREEN) if target == "blue" else (GREEN, BLUE)
    exp = _corrected_toward(scene_description(obs), correct=correct, wrong=wrong)
    assert policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)])).action == Action.move(target)


def test_experience_with_no_landmark_similarity_is_not_claimed(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    _, other_text, chosen_text = _other_than(baseline.action.viewpoint_id)
    exp = _corrected_toward(scene_description(obs), correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.0)]))
    assert dec.action == baseline.action  # a zero-trust experience has no weight ...
    assert "Past experience" not in dec.thinking  # ... so the explanation must not claim it was followed


def test_experience_from_a_different_scene_is_ignored(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    _, other_text, chosen_text = _other_than(baseline.action.viewpoint_id)
    exp = _corrected_toward("a garage with a red car and a workbench", correct=other_text, wrong=chosen_text)
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == baseline.action
    assert "Past experience" not in dec.thinking


def test_successful_experience_votes_for_what_worked(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    other, other_text, _ = _other_than(baseline.action.viewpoint_id)
    exp = _past(scene_description(obs), other_text, outcome={"sr": 1.0, "ne": 0.5}, id="exp_ok")
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == Action.move(other)
    assert "a decision that worked" in dec.thinking


def test_failed_experience_without_revision_gives_no_guidance(policy: BuiltinPolicy) -> None:
    obs = _hall()
    baseline = policy.decide_sync(_ctx(obs))
    _, other_text, _ = _other_than(baseline.action.viewpoint_id)
    exp = _past(scene_description(obs), other_text, outcome={"sr": 0.0}, id="exp_failed")
    dec = policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)]))
    assert dec.action == baseline.action and "Past experience" not in dec.thinking


def test_corrected_stop_at_identical_scene_makes_it_stop(policy: BuiltinPolicy) -> None:
    obs = _hall()
    prev = [_previous()]
    baseline = policy.decide_sync(_ctx(obs, prev=prev))
    assert baseline.action.type == "move"  # one move in: far from the usual route length
    exp = make.experience(
        "exp_stop",
        ["hallway", "piano"],
        INSTRUCTION,
        scenes=[
            make.scene(0, "e0", "an entryway with a coat rack"),
            make.scene(1, "e1", scene_description(obs)),
        ],
        decisions=[
            make.decision_record(0, "e0", "e1"),
            make.decision_record(1, "e1", "e2", chosen_text=BLUE),
        ],
        revised=make.revised_decision(
            1,
            None,
            thinking="The destination is here.",
            planning="Stop here.",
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
    exp = make.experience(
        "exp_stop0",
        ["hallway"],
        INSTRUCTION,
        scenes=[make.scene(0, "e0", scene_description(obs))],
        decisions=[make.decision_record(0, "e0", "e1")],
        revised=make.revised_decision(0, None),
    )
    assert policy.decide_sync(_ctx(obs, experiences=[(exp, 0.9)])).action.type == "move"


def test_stops_when_there_is_nowhere_to_go(policy: BuiltinPolicy) -> None:
    dec = policy.decide_sync(_ctx(make.observation("dead_end", description="a closet")))
    assert dec.action == Action.stop()
    assert "nowhere to go" in dec.thinking


def test_stops_on_the_last_allowed_step(policy: BuiltinPolicy) -> None:
    dec = policy.decide_sync(_ctx(_hall(), prev=[_previous()], max_steps=2))
    assert dec.action == Action.stop()
    assert "last" in dec.thinking and "(2)" in dec.thinking


def test_stops_after_max_moves(policy: BuiltinPolicy) -> None:
    prev = [
        (
            make.observation(
                f"p{i}",
                description=f"corridor {i}",
                candidates=[make.candidate(f"p{i + 1}", text="a corridor")],
            ),
            make.decision(i, f"p{i}", f"p{i + 1}"),
        )
        for i in range(policy.params.max_moves)
    ]
    dec = policy.decide_sync(_ctx(_hall(), prev=prev))
    assert dec.action == Action.stop()
    assert f"walked {policy.params.max_moves} moves" in dec.thinking
    # one move fewer, with the target ("piano") nowhere in view, it keeps going
    assert policy.decide_sync(_ctx(_hall(), prev=prev[:-1])).action.type == "move"


def test_turn_word_picks_the_side(policy: BuiltinPolicy) -> None:
    # identical captions left and right; the tie-break by id would pick "a_right", the turn cue must win
    obs = make.observation(
        "here",
        heading=1.0,
        candidates=[
            make.candidate("a_right", 1.0 + math.pi / 2, text="a hallway"),
            make.candidate("b_left", 1.0 - math.pi / 2, text="a hallway"),
        ],
    )
    left = policy.decide_sync(_ctx(obs, "Turn left into the hallway. Stop at the piano."))
    assert left.action == Action.move("b_left")
    right = policy.decide_sync(_ctx(obs, "Turn right into the hallway. Stop at the piano."))
    assert right.action == Action.move("a_right")


def test_stairs_cue_prefers_the_sloped_candidate(policy: BuiltinPolicy) -> None:
    obs = make.observation(
        "here",
        candidates=[
            make.candidate("a_flat", 0.3, elevation=0.0, text="a staircase"),
            make.candidate("b_down", -0.3, elevation=-0.4, text="a staircase"),
            make.candidate("c_up", -0.3, elevation=0.4, text="a staircase"),
        ],
    )
    assert policy.decide_sync(_ctx(obs, "Go up the stairs. Stop at the bed.")).action == Action.move("c_up")
    assert policy.decide_sync(_ctx(obs, "Go down the stairs. Stop at the sofa.")).action == Action.move(
        "b_down"
    )


def test_caption_matching_the_instruction_wins(policy: BuiltinPolicy) -> None:
    obs = make.observation(
        "here",
        candidates=[
            make.candidate("a", 0.4, text="a garage with a car"),
            make.candidate("b", -0.4, text="a kitchen with a fridge and a stove"),
        ],
    )
    dec = policy.decide_sync(_ctx(obs, "Walk into the kitchen. Stop next to the fridge."))
    assert dec.action == Action.move("b")


def test_revisiting_is_penalised(policy: BuiltinPolicy) -> None:
    # going back to 'entry' (already visited) scores the revisit penalty; the same caption elsewhere wins
    obs = make.observation(
        "here",
        candidates=[make.candidate("entry", text="a hallway"), make.candidate("zz_new", text="a hallway")],
    )
    dec = policy.decide_sync(_ctx(obs, prev=[_previous()]))
    assert dec.action == Action.move("zz_new")


# -- lessons: from other buildings, they carry over -----------------------------------------------------------------


def _lesson_hit(goal: str, right: str, wrong: str, similarity: float = 0.9) -> LessonHit:
    lesson = Lesson(
        kind="move", goal=goal, step_index=0, right_text=right, right_direction="", wrong_text=wrong
    )
    return LessonHit(
        lesson=lesson, similarity=similarity, experience_id="exp_elsewhere", environment_id="other"
    )


def _bathroom() -> Observation:
    """Leaving a bathroom: the caption that mentions the bathroom is the wrong way, text similarity prefers it."""
    return make.observation(
        "bath",
        description="a small bathroom",
        candidates=[
            make.candidate("sink", 0.4, distance=2.0, text="a bathroom with a sink and a mirror"),
            make.candidate("hall", -0.4, distance=2.0, text="a wooden door opening onto a corridor"),
        ],
    )


def test_lessons_from_other_buildings_turn_a_text_match_around(policy: BuiltinPolicy) -> None:
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    plain = policy.decide_sync(_ctx(_bathroom(), instruction))
    assert plain.action == Action.move("sink")  # what the bare text similarity does
    lessons = [
        _lesson_hit(
            "Leave the bathroom", "a door leading to a hallway", "a bathroom with a toilet and a sink"
        ),
        _lesson_hit("Walk out of the bathroom", "a corridor with a wooden floor", "a bathroom with a shower"),
    ]
    ctx = _ctx(_bathroom(), instruction)
    ctx = replace(ctx, lessons=LessonContext(move=[lessons, []]))
    taught = policy.decide_sync(ctx)
    assert taught.action == Action.move("hall")
    assert re.search(r"lesson [+]\d\.\d\d", taught.thinking) and "Lessons from tasks like" in taught.thinking
    assert taught.sub_goal == "Exit the bathroom"


class _CountingEmbedder:
    """The real embedder, noting every text it is asked to embed."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.asked = inner, []
        self.model_name, self.dimension = inner.model_name, inner.dimension

    def embed(self, texts: Sequence[str]) -> Any:
        self.asked += list(texts)
        return self.inner.embed(texts)

    def embed_bulk(self, texts: Sequence[str]) -> Any:
        return self.embed(texts)


def test_retrieved_lessons_bring_their_look_vectors_so_a_step_embeds_none_of_their_captions(
    embedder,
) -> None:
    """The index keeps each move lesson's right and wrong way embedded (written with the lesson): a step votes
    with them and asks the embedder for none of the retrieved lessons' captions, deciding exactly as it does
    with hits that came without them (whose captions it embeds itself)."""
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    right, wrong = "a door leading to a hallway", "a bathroom with a toilet and a sink"
    lesson = Lesson(kind="move", goal="Leave the bathroom", step_index=0, right_text=right, wrong_text=wrong)
    retriever = ExperienceRetriever(
        embedder, InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)
    )
    retriever.add([make.experience("exp_elsewhere", ["bathroom"], environment_id="other", lessons=[lesson])])
    (hits,) = retriever.lessons_for(["Exit the bathroom"], "move", 5)
    assert hits[0].looks is not None and hits[0].looks.shape == (2, embedder.dimension)
    assert hits[0].looks == pytest.approx(embedder.embed([right, wrong]), abs=1e-6)
    counting = _CountingEmbedder(embedder)
    policy = BuiltinPolicy(counting)
    kept = policy.decide_sync(replace(_ctx(_bathroom(), instruction), lessons=LessonContext(move=[hits, []])))
    assert kept.action == Action.move("hall") and "Lessons from tasks like" in kept.thinking
    assert right not in counting.asked and wrong not in counting.asked
    bare = [replace(h, looks=None) for h in hits]
    embedded = policy.decide_sync(
        replace(_ctx(_bathroom(), instruction), lessons=LessonContext(move=[bare, []]))
    )
    assert right in counting.asked and wrong in counting.asked
    assert (embedded.action, embedded.thinking) == (kept.action, kept.thinking)


def test_lessons_about_an_unrelated_sub_goal_change_nothing(policy: BuiltinPolicy) -> None:
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    unrelated = [_lesson_hit("Go up the stairs", "a corridor", "a bathroom", similarity=0.0)]
    ctx = replace(_ctx(_bathroom(), instruction), lessons=LessonContext(move=[unrelated, []]))
    assert policy.decide_sync(ctx).action == Action.move("sink")


def _judged_elsewhere(embedder, *judgments: tuple[str, str, str]) -> SessionOptionJudgments:
    """Option judgments (goal, option caption, verdict) from another building, in a real in-memory index."""
    lessons = [
        Lesson(kind="option", goal=g, step_index=0, option_text=o, verdict=v)  # type: ignore[arg-type]
        for g, o, v in judgments
    ]
    retriever = ExperienceRetriever(
        embedder, InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)
    )
    retriever.add([make.experience("exp_elsewhere", ["bathroom"], environment_id="other", lessons=lessons)])
    return SessionOptionJudgments(retriever)


def test_option_judgments_from_other_buildings_turn_a_text_match_around(
    policy: BuiltinPolicy, embedder
) -> None:
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    judge = _judged_elsewhere(
        embedder,
        ("Leave the bathroom", "a door opening onto a hallway", "the_way"),
        ("Leave the bathroom", "a bathroom with a sink and a mirror", "not_the_way"),
        ("Walk out of the bathroom", "a bathroom with a sink", "not_the_way"),
    )
    ctx = replace(_ctx(_bathroom(), instruction), lessons=LessonContext(options=judge))
    taught = policy.decide_sync(ctx)
    assert taught.action == Action.move("hall")  # the bare text similarity picks the sink (previous test)
    assert (
        re.search(r"options [+]\d\.\d\d", taught.thinking) and "judgments of options like" in taught.thinking
    )


def test_option_judgments_unlike_the_options_or_the_sub_goal_do_not_vote(
    policy: BuiltinPolicy, embedder
) -> None:
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    judge = _judged_elsewhere(embedder, ("Go up the stairs", "a staircase with a railing", "not_the_way"))
    ctx = replace(_ctx(_bathroom(), instruction), lessons=LessonContext(options=judge))
    decision = policy.decide_sync(ctx)
    assert decision.action == Action.move("sink") and "judgments of options" not in decision.thinking


@dataclass
class _CountingJudge:
    """An OptionJudge that records how many options each step asks about, then asks `judge`."""

    judge: SessionOptionJudgments
    asked: list[int]

    def near(self, goal: Any, options: Any, k: int) -> Any:
        self.asked.append(len(options))
        return self.judge.near(goal, options, k)


def test_options_too_far_behind_to_win_are_not_asked_about_and_the_choice_stays_the_same(
    policy: BuiltinPolicy, embedder
) -> None:
    """A vote lies within ±w_option, so an option scoring more than 2 × w_option below the best is not looked up
    (a smaller per-step query): here the way back, where the agent has been, is not chosen although its judgments
    say it is the way; with a weight large enough to matter it is asked about and wins."""
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    came_from = make.observation(
        "entry", description="a hallway", candidates=[make.candidate("bath", distance=2.0, text="a bathroom")]
    )
    bathroom = make.observation(
        "bath",
        description="a small bathroom",
        candidates=[
            make.candidate("sink", 0.4, distance=2.0, text="a bathroom with a sink and a mirror"),
            make.candidate("hall", -0.4, distance=2.0, text="a wooden door opening onto a corridor"),
            make.candidate("entry", 3.1, distance=2.0, text="a hallway with a rug"),
        ],
    )
    judge = _judged_elsewhere(
        embedder,
        ("Exit the bathroom", "a hallway with a rug", "the_way"),
        ("Exit the bathroom", "a wooden door opening onto a corridor", "not_the_way"),
    )
    asked: list[int] = []
    counting = _CountingJudge(judge, asked)

    ctx = replace(
        _ctx(bathroom, instruction, prev=[(came_from, make.decision(0, "entry", "bath"))]),
        lessons=LessonContext(options=counting),
    )
    decision = policy.decide_sync(replace(ctx, policy_state={}))
    assert asked == [2] and decision.action != Action.move("entry")
    heavy = BuiltinPolicy(embedder, replace(policy.params, w_option=3.0))
    assert heavy.decide_sync(replace(ctx, policy_state={})).action == Action.move("entry")
    assert asked == [2, 3]


def test_a_step_where_only_the_best_option_can_win_asks_for_no_judgments(
    policy: BuiltinPolicy, embedder
) -> None:
    """With every other option more than 2 × w_option behind the best, no vote can change the choice: the step
    asks the store nothing and moves where it would without judgments; with the default weight it asks."""
    instruction = "Exit the bathroom. Stop at the top of the stairs."
    judge = _judged_elsewhere(
        embedder,
        ("Exit the bathroom", "a bathroom with a sink and a mirror", "not_the_way"),
        ("Exit the bathroom", "a wooden door opening onto a corridor", "the_way"),
    )
    asked: list[int] = []
    counting = _CountingJudge(judge, asked)

    ctx = replace(_ctx(_bathroom(), instruction), lessons=LessonContext(options=counting))
    light = BuiltinPolicy(embedder, replace(policy.params, w_option=1e-4))
    alone = light.decide_sync(replace(ctx, lessons=LessonContext(), policy_state={}))
    decision = light.decide_sync(replace(ctx, policy_state={}))
    assert asked == [] and decision.action == alone.action == Action.move("sink")
    assert "judgments of options" not in decision.thinking
    policy.decide_sync(replace(ctx, policy_state={}))
    assert asked == [2]


def _corridor(moves: int) -> list[tuple[Observation, Decision]]:
    return [
        (
            make.observation(
                f"p{i}",
                description=f"corridor {i}",
                candidates=[make.candidate(f"p{i + 1}", text="a corridor")],
            ),
            make.decision(i, f"p{i}", f"p{i + 1}"),
        )
        for i in range(moves)
    ]


def _state_at(policy: BuiltinPolicy, moves: int) -> dict[str, float]:
    """The stop state the policy records in the hallway after `moves` moves."""
    ctx = _ctx(_hall(), prev=_corridor(moves))
    policy.decide_sync(ctx)
    return ctx.policy_state["stop_states"][str(moves)]


def _stop_states(embedder, state: dict[str, float], here: str, after: str, n: int) -> SessionStopStates:
    """A store of n stop-state judgments from another building, all of states next to `state`."""
    judged = [
        Lesson(
            kind="stop_state",
            goal="the piano",
            step_index=int(state["moves"]),
            state={**state, "final_sim": state["final_sim"] + 0.0001 * (i % 7)},
            verdict=here,  # type: ignore[arg-type]
            next_verdict=after,  # type: ignore[arg-type]
        )
        for i in range(n)
    ]
    retriever = ExperienceRetriever(
        embedder, InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)
    )
    retriever.add(
        [
            make.experience(
                f"exp_elsewhere_{j}", ["piano"], environment_id="other", lessons=judged[j : j + 500]
            )
            for j in range(0, n, 500)
        ]
    )
    return SessionStopStates(retriever)


def test_judged_stop_states_from_another_building_make_it_walk_past_its_move_budget(policy, embedder) -> None:
    moves = policy.params.max_moves
    ctx = _ctx(_hall(), prev=_corridor(moves))
    assert policy.decide_sync(ctx).action == Action.stop()  # its own rule: the usual length is walked
    judge = _stop_states(
        embedder, _state_at(policy, moves), "go_on", "stop_here", policy.params.stop_model_min_rows
    )
    ctx = replace(_ctx(_hall(), prev=_corridor(moves)), lessons=LessonContext(stop_states=judge))
    dec = policy.decide_sync(ctx)
    assert dec.action.type == "move"
    assert "Walking on is the better bet" in dec.thinking and "100 points less likely" in dec.thinking
    recorded = ctx.policy_state["stop_states"][str(moves)]  # reflection will judge it
    assert list(recorded) == list(STOP_FEATURES) and recorded["moves"] == float(moves)


def test_judged_stop_states_make_it_stop_early_but_never_before_the_least_moves(policy, embedder) -> None:
    judge = _stop_states(
        embedder, _state_at(policy, 2), "stop_here", "go_on", policy.params.stop_model_min_rows
    )
    ctx = replace(_ctx(_hall(), prev=_corridor(2)), lessons=LessonContext(stop_states=judge))
    walked_on = policy.decide_sync(_ctx(_hall(), prev=_corridor(2))).action
    assert walked_on.type == "move"  # its own rule walks on
    dec = policy.decide_sync(ctx)
    assert dec.action == Action.stop() and "Stopping here is the better bet" in dec.thinking
    # where it would have walked on to, so that reflection can judge stopping against it
    assert ctx.policy_state["stop_next"] == {"2": walked_on.viewpoint_id}
    early = replace(_ctx(_hall(), prev=_corridor(1)), lessons=LessonContext(stop_states=judge))
    assert policy.decide_sync(early).action.type == "move"  # one move is fewer than stop_state_min_moves


def test_too_few_judged_stop_states_leave_the_policy_own_rule(policy, embedder) -> None:
    moves = policy.params.max_moves
    state = _state_at(policy, moves)
    judge = _stop_states(embedder, state, "go_on", "stop_here", policy.params.stop_model_min_rows - 1)
    ctx = replace(_ctx(_hall(), prev=_corridor(moves)), lessons=LessonContext(stop_states=judge))
    dec = policy.decide_sync(ctx)
    assert dec.action == Action.stop() and f"walked {moves} moves" in dec.thinking


# -- the stop model for the LLM decider: a hint in the per-step part of its prompt --------------------------------


async def test_the_llm_decider_reads_the_stop_model_as_a_hint_in_the_per_step_part_of_its_prompt(
    policy, embedder
) -> None:
    moves = policy.params.max_moves
    rows = policy.params.stop_model_min_rows
    judge = _stop_states(embedder, _state_at(policy, moves), "go_on", "stop_here", rows)
    answer = json.dumps({"thinking": "Here.", "planning": "Stop.", "action": "A"})
    llm = ScriptedLLM([answer, answer])
    ctx = replace(_ctx(_hall(), prev=_corridor(moves)), lessons=LessonContext(stop_states=judge))
    await MultiStepDecider(llm, PromptGenerator(), advisor=policy).decide(ctx)
    user = llm.calls[0]["messages"][1].text
    assert (
        "Learnt stop odds (a hint from past episodes, not an order): The store's judged stops favour walking "
        f"on: learnt from {rows} judged past situations, after {moves} moves this place is 100 points less "
        "likely the destination than the next one.\n"
    ) in user
    fixed, trajectory, _step = PromptGenerator().parts(ctx)
    assert user.startswith(fixed + trajectory)  # per-step: what a server's prefix cache reuses is unchanged
    recorded = ctx.policy_state["stop_states"][str(moves)]  # reflection judges an LLM session's places too
    assert list(recorded) == list(STOP_FEATURES) and recorded["moves"] == float(moves)
    plain = _ctx(_hall(), prev=_corridor(moves))  # no stop-state judgments in the session: no hint, no change
    await MultiStepDecider(llm, PromptGenerator(), advisor=policy).decide(plain)
    expected = PromptGenerator().build(_ctx(_hall(), prev=_corridor(moves)))[1].text
    assert llm.calls[1]["messages"][1].text == expected and "Learnt stop odds" not in expected


def test_the_stop_advisor_keeps_the_way_walked_as_the_built_in_policy_does(policy, embedder) -> None:
    """The stop state's `walked` is the length of the moves made: the advisor adds the distance of the option
    the LLM chose, from the options it saw at the step before."""
    judge = _stop_states(embedder, _state_at(policy, 1), "go_on", "stop_here", 10)  # too few: no advice
    entry, first = _previous()
    ctx = replace(_ctx(entry), lessons=LessonContext(stop_states=judge))
    assert policy.stop_advice(ctx) is None and "walked" not in ctx.policy_state
    state = ctx.policy_state
    later = replace(
        _ctx(_hall(), prev=[(entry, first)]),
        step_index=1,
        policy_state=state,
        lessons=LessonContext(stop_states=judge),
    )
    assert policy.stop_advice(later) is None
    assert state["walked"] == 2.0 and state["stop_states"]["1"]["walked"] == 2.0


async def test_a_failing_stop_advisor_costs_the_llm_step_nothing_but_the_hint(policy, embedder) -> None:
    class Broken:
        def stop_advice(self, ctx: DecisionContext) -> str | None:
            raise ConnectionError("the embedder's worker died")

    judge = _stop_states(embedder, _state_at(policy, 2), "go_on", "stop_here", 10)
    llm = ScriptedLLM([json.dumps({"thinking": "Here.", "planning": "Stop.", "action": "A"})])
    ctx = replace(_ctx(_hall(), prev=_corridor(2)), lessons=LessonContext(stop_states=judge))
    decision = await MultiStepDecider(llm, PromptGenerator(), advisor=Broken()).decide(ctx)
    assert decision.action == Action.stop() and not decision.fallback
    assert "Learnt stop odds" not in llm.calls[0]["messages"][1].text
