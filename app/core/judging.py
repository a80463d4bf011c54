"""Judging an episode's decisions for the lessons reflection writes: every step against the reference path when
it is known (not only the first wrong one), else only the end, from a person's verdict (weakly trusted)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

from app.core.episode import EpisodeState, Feedback, StepRecord
from app.core.instruction import split_instruction
from app.core.lessons import MAX_LESSONS, MAX_STATE, TRUST, Lesson, clip
from app.core.navgraph import NavigationGraph
from app.core.stopping import BEYOND_POLICY_KEY, NEXT_POLICY_KEY, STATE_POLICY_KEY

SUCCESS_DISTANCE = 3.0
MAX_BEYOND = (
    8  # places past the stop walked on to and recorded, per episode (AgentConfig.look_past_stop's cap)
)


class _Route:
    """Where the reference path's goal is, and which sub-instruction was due at each point of the route."""

    def __init__(self, graph: NavigationGraph, reference_path: Sequence[str], instruction: str) -> None:
        self.graph = graph
        self.goal = reference_path[-1]
        self.length = max(graph.path_length(list(reference_path)), 1e-6)
        self.start = reference_path[0]
        self.subs = split_instruction(instruction)

    def distance(self, viewpoint: str) -> float:
        return self.graph.distance(viewpoint, self.goal) if viewpoint in self.graph else math.inf

    def due(self, viewpoint: str) -> str:
        """The sub-instruction due at `viewpoint`, by how far along the route it is (progress toward the goal)."""
        progress = 1.0 - min(self.distance(viewpoint) / self.length, 1.0)
        index = min(int(progress * len(self.subs)), len(self.subs) - 1)
        return self.subs[index].text


def judge_steps(state: EpisodeState, graph: NavigationGraph, reference_path: Sequence[str]) -> list[Lesson]:
    """Every step judged against the reference path: a move lesson wherever moving on was right, a stop lesson
    wherever the agent stopped or stood at the destination (so should have stopped), an option judgment
    for every listed option wherever it stood on the reference path, and a stop-state judgment wherever the
    policy recorded its stop state (app/core/stopping.py)."""
    if not reference_path or any(vp not in graph for vp in reference_path):
        return []
    route = _Route(graph, reference_path, state.instruction)
    final = route.subs[-1].target_text
    on_path = set(reference_path[:-1])
    lessons: list[Lesson] = []
    options: list[Lesson] = []
    states = _stop_states(state)
    moves = 0
    for position, step in enumerate(state.steps):
        here = route.distance(step.viewpoint_id)
        if not math.isfinite(here):
            break  # off the registered graph: nothing after this can be judged
        move = _move_lesson(step, route, here, moves)
        if move is not None:
            lessons.append(move)
        stop = _stop_lesson(step, final, here, moves)
        if stop is not None:
            lessons.append(stop)
        if step.viewpoint_id in on_path:
            on_path.discard(step.viewpoint_id)  # a place revisited is judged once
            options += _option_lessons(step, route, here)
        recorded = states.get(str(step.step_index))
        if recorded:
            following = state.steps[position + 1] if position + 1 < len(state.steps) else None
            after = route.distance(
                following.viewpoint_id if following is not None else _would_move_to(state, step)
            )
            lessons.append(
                _stop_state_lesson(
                    final,
                    step.step_index,
                    moves,
                    recorded,
                    *_place_verdicts(here, after),
                )
            )
        if step.decision.action.type == "move":
            moves += 1
    lessons += _beyond_lessons(state, route, final)
    return (lessons + options)[:MAX_LESSONS]


def _beyond_lessons(state: EpisodeState, route: _Route, final: str) -> list[Lesson]:
    """Stop-state judgments of the places walked on to past the stop (BEYOND_POLICY_KEY; app/core/walking_on.py,
    by the simulator or a robot asked to): what stopping there, or walking on from there, would have brought.
    Malformed entries are skipped."""
    raw = state.policy_state.get(BEYOND_POLICY_KEY)
    if not isinstance(raw, dict):
        return []
    out = []
    for key, entry in list(raw.items())[:MAX_BEYOND]:
        if not isinstance(entry, dict) or not str(key).isdigit():
            continue
        recorded = _numbers(entry.get("state"))
        at, nxt = entry.get("at"), entry.get("next")
        here = route.distance(at) if isinstance(at, str) else math.inf
        if not recorded or not math.isfinite(here):
            continue
        after = route.distance(nxt) if isinstance(nxt, str) else math.inf
        out.append(
            _stop_state_lesson(
                final,
                int(key),
                int(recorded.get("moves", 0.0)),
                recorded,
                *_place_verdicts(here, after),
            )
        )
    return out


def _place_verdicts(
    here: float, after: float
) -> tuple[Literal["stop_here", "go_on"], Literal["stop_here", "go_on"] | None]:
    """A stop-state judgment's verdicts from the goal distances of its place and of the next one (None where the
    next place is not known or off the graph)."""
    verdict: Literal["stop_here", "go_on"] = "stop_here" if here < SUCCESS_DISTANCE else "go_on"
    if not math.isfinite(after):
        return verdict, None
    return verdict, "stop_here" if after < SUCCESS_DISTANCE else "go_on"


def _stop_state_lesson(
    final: str,
    step_index: int,
    moves: int,
    recorded: dict[str, float],
    verdict: Literal["stop_here", "go_on"],
    next_verdict: Literal["stop_here", "go_on"] | None,
    judged_by: Literal["reference_path", "feedback"] = "reference_path",
) -> Lesson:
    """A stop-state judgment of one recorded state, trusted as its judge is."""
    return Lesson(
        kind="stop_state",
        goal=clip(final),
        step_index=step_index,
        moves=moves,
        state=recorded,
        verdict=verdict,
        next_verdict=next_verdict,
        trust=TRUST[judged_by],
        judged_by=judged_by,
    )


def _would_move_to(state: EpisodeState, step: StepRecord) -> str:
    """Where the policy would have moved at the place it stopped at, as it recorded: one of the step's listed
    options, else "" (no such place, so the next place is not judged)."""
    raw = state.policy_state.get(NEXT_POLICY_KEY)
    if step.decision.action.type != "stop" or not isinstance(raw, dict):
        return ""
    target = raw.get(str(step.step_index))
    listed = {c.viewpoint_id for c in step.candidates}
    return target if isinstance(target, str) and target in listed else ""


def _stop_states(state: EpisodeState) -> dict[str, dict[str, float]]:
    """The stop state the policy recorded at each step (by step index), where it recorded one: only numbers,
    whatever the session's policy state holds, so a malformed entry is skipped rather than judged."""
    raw = state.policy_state.get(STATE_POLICY_KEY)
    if not isinstance(raw, dict):
        return {}
    out: dict[str, dict[str, float]] = {}
    for key, value in raw.items():
        numbers = _numbers(value)
        if numbers:
            out[str(key)] = numbers
    return out


def _numbers(value: object) -> dict[str, float]:
    """A recorded stop state: names to finite numbers, at most MAX_STATE; {} for anything else."""
    if not isinstance(value, dict) or not value:
        return {}
    if not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value.values()
    ):
        return {}
    return {str(k)[:40]: float(v) for k, v in list(value.items())[:MAX_STATE]}


def _option_lessons(step: StepRecord, route: _Route, here: float) -> list[Lesson]:
    """Every listed option of a place on the reference path judged under the sub-instruction due there: the
    way (the option nearest the goal, when it brings the agent closer) or not the way (all the others).

    Only places on the reference path: there the due sub-instruction is known, so the judgment reads the way
    a policy on course will ask it; off the path the way on is mostly back, whatever the instruction says."""
    options = [(route.distance(c.viewpoint_id), c.viewpoint_id, c) for c in step.candidates]
    options = [o for o in options if math.isfinite(o[0])]
    if not options:
        return []
    best_distance, best_id, _ = min(options, key=lambda o: (o[0], o[1]))
    goal = clip(route.due(step.viewpoint_id))
    return [
        Lesson(
            kind="option",
            goal=goal,
            step_index=step.step_index,
            option_text=clip(c.text),
            option_direction=c.direction,
            verdict="the_way" if vid == best_id and best_distance < here - 1e-6 else "not_the_way",
        )
        for _, vid, c in options
    ]


def _move_lesson(step: StepRecord, route: _Route, here: float, moves: int) -> Lesson | None:
    """The right way from this place (the candidate nearest the goal), and the chosen one when it was worse."""
    options = [(route.distance(c.viewpoint_id), c.viewpoint_id, c) for c in step.candidates]
    options = [o for o in options if math.isfinite(o[0])]
    if not options or here < SUCCESS_DISTANCE:
        return None  # nowhere known to go, or already at the destination (a stop lesson covers it)
    best_distance, _, best = min(options, key=lambda o: (o[0], o[1]))
    if best_distance >= here - 1e-6:
        return None  # no listed option brings the agent closer: not a lesson about which way to go
    action = step.decision.action
    chosen = next((c for c in step.candidates if c.viewpoint_id == action.viewpoint_id), None)
    wrong = chosen is not None and route.distance(chosen.viewpoint_id) > best_distance + 1e-6
    goal = step.decision.sub_goal or route.due(step.viewpoint_id)
    return Lesson(
        kind="move",
        goal=clip(goal),
        step_index=step.step_index,
        moves=moves,
        right_text=clip(best.text),
        right_direction=best.direction,
        wrong_text=clip(chosen.text) if wrong and chosen is not None else "",
        wrong_direction=chosen.direction
        if wrong and chosen is not None
        else ("here" if action.type == "stop" else ""),
        place=clip(step.description.split("\n", 1)[0]),
    )


def _stop_lesson(step: StepRecord, final: str, here: float, moves: int) -> Lesson | None:
    """A stop that was right or wrong, or a move away from the destination (it should have stopped)."""
    stopped = step.decision.action.type == "stop"
    at_goal = here < SUCCESS_DISTANCE
    if not stopped and not at_goal:
        return None
    if not stopped and at_goal and step.decision.action.type == "move":
        verdict: Literal["stop_here", "go_on"] = "stop_here"  # walked past the destination
    else:
        verdict = "stop_here" if at_goal else "go_on"
    return Lesson(
        kind="stop",
        goal=clip(final),
        step_index=step.step_index,
        moves=moves,
        place=clip(step.description.split("\n", 1)[0]),
        verdict=verdict,
    )


def lessons_from_feedback(state: EpisodeState, feedback: Feedback) -> list[Lesson]:
    """Without a reference path only the end can be judged, from a person's success/failure verdict (never from
    the comment's text, which is the robot's data): a stop lesson at the final place, weakly trusted."""
    if not state.steps or feedback.success is None:
        return []
    last = state.steps[-1]
    final = split_instruction(state.instruction)[-1].target_text
    moves = sum(1 for s in state.steps if s.decision.action.type == "move")
    recorded = _stop_states(state).get(str(last.step_index))
    verdict: Literal["stop_here", "go_on"] = "stop_here" if feedback.success else "go_on"
    judged = (
        [_stop_state_lesson(final, last.step_index, moves, recorded, verdict, None, "feedback")]
        if recorded
        else []
    )
    return judged + [
        Lesson(
            kind="stop",
            goal=clip(final),
            step_index=last.step_index,
            moves=moves,
            place=clip(last.description.split("\n", 1)[0]),
            verdict="stop_here" if feedback.success else "go_on",
            trust=TRUST["feedback"],
            judged_by="feedback",
        )
    ]
