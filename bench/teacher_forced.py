"""Teacher forcing for the lesson studies (scripts/lesson_study.py, scripts/option_study.py): a policy decides at
every place of an episode's reference path, but the walk always follows the path, so each decision can be scored
against the next reference viewpoint."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from typing import Any

from app.core.decision import Action, Decision
from app.core.perception import scene_description
from app.core.policy import DecisionContext, LessonContext
from app.core.topological_map import VerbalTopologicalMap
from app.sim.world import Episode, NavigationWorld


def reference_walk(
    world: NavigationWorld, episode: Episode, policy: Any, lessons: LessonContext
) -> Iterator[tuple[int, Decision, str | None]]:
    """(step, the policy's decision, the next reference viewpoint or None at the last place) along the path;
    the map records the reference move whatever the policy chose. `policy` has `decide_sync` (BuiltinPolicy)."""
    vmap = VerbalTopologicalMap()
    state: dict[str, Any] = {}
    heading = episode.heading
    for i, vp in enumerate(episode.path):
        obs = world.observe(episode.scan, vp, heading)
        vmap.observe(obs, scene_description(obs))
        ctx = DecisionContext(
            step_index=i,
            instruction=episode.instruction,
            landmarks=[],
            observation=obs,
            map=vmap,
            experiences=[],
            policy_state=state,
            lessons=lessons,
        )
        decision = policy.decide_sync(ctx)
        state = ctx.policy_state
        nxt = episode.path[i + 1] if i + 1 < len(episode.path) else None
        yield i, decision, nxt
        if nxt is None:
            return
        vmap.record(
            Decision(step_index=i, viewpoint_id=vp, thinking="", planning="", action=Action.move(nxt))
        )
        heading = world.heading_after_move(episode.scan, vp, nxt)


def tally(counts: Counter[str], walk: Iterable[tuple[int, Decision, str | None]]) -> None:
    """Score one reference walk into `counts`: m0/n0 right first moves of all first moves, m1/n1 the same for
    later moves, early the stops before the last place, stop/nstop the stops at the last place."""
    for i, decision, nxt in walk:
        stopped = decision.action.type == "stop"
        if nxt is None:
            counts["nstop"] += 1
            counts["stop"] += stopped
            return
        key = "0" if i == 0 else "1"
        counts["n" + key] += 1
        counts["m" + key] += decision.action.type == "move" and decision.action.viewpoint_id == nxt
        counts["early"] += stopped
