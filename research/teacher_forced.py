"""Teacher forcing for the studies (research/option_study.py; the building split for research/stop_study.py too):
a policy decides at every place of an episode's reference path, but the walk always follows the path, so each
decision can be scored against the next reference viewpoint."""

from __future__ import annotations

import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from app.core.decision import Action, Decision
from app.core.instruction import split_instruction
from app.core.lessons import Lesson
from app.core.perception import candidate_lines, scene_description
from app.core.policy import DecisionContext, LessonContext
from app.core.ports import LessonHit
from app.core.topological_map import VerbalTopologicalMap
from app.sim.world import Episode, NavigationWorld

# What a study's steps are given: one stop lesson that never votes, so the policy's `_lesson_votes` (which a
# study replaces with its own vote) runs at every step.
STUDY_LESSONS = LessonContext(stop=[LessonHit(Lesson(kind="stop", goal="-", step_index=0), 0.0, "-", "-")])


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


def reference_judgments(world: NavigationWorld, episodes: Iterable[Episode]) -> list[dict[str, Any]]:
    """Every listed option at every place of each episode's reference path, judged as reflection's judge does for
    an agent on course: {"goal": the sub-instruction due by the route's progress, "text": what the option looks
    like, "y": +1 for the option nearest the goal when it brings the agent closer, 0 for that option when it
    does not, -1 for the others}."""
    rows = []
    for ep in episodes:
        g = world.graph(ep.scan)
        goal = ep.path[-1]
        length = max(g.path_length(list(ep.path)), 1e-6)
        subs = split_instruction(ep.instruction)
        heading = ep.heading
        for i, vp in enumerate(ep.path[:-1]):
            obs = world.observe(ep.scan, vp, heading)
            here = g.distance(vp, goal)
            sub = subs[min(int((1.0 - min(here / length, 1.0)) * len(subs)), len(subs) - 1)].text
            ds = [(g.distance(ln.viewpoint_id, goal), ln) for ln in candidate_lines(obs)]
            best = min(ds, key=lambda x: x[0])
            for d, ln in ds:
                right = ln is best[1] and d < here - 1e-6
                label = 1 if right else (-1 if d > here + 1e-6 or ln is not best[1] else 0)
                rows.append({"goal": sub, "text": ln.text or ln.direction, "y": label})
            heading = world.heading_after_move(ep.scan, vp, ep.path[i + 1])
    return rows


def compare(
    world: NavigationWorld, episodes: Iterable[Episode], policies: dict[str, Any]
) -> dict[str, Counter[str]]:
    """Walk every episode teacher-forced under each policy whose lesson vote a study replaces, tallied by name
    (every step gets `STUDY_LESSONS`)."""
    stats: dict[str, Counter[str]] = {name: Counter() for name in policies}
    for ep in episodes:
        for name, policy in policies.items():
            tally(stats[name], reference_walk(world, ep, policy, STUDY_LESSONS))
    return stats


def accuracy(counts: Counter[str]) -> str:
    """One line of a tally: move accuracy at the first move, later and overall, and stops at the goal."""
    moves = counts["n0"] + counts["n1"]
    return (
        f"first move {100 * counts['m0'] / max(counts['n0'], 1):.1f}  "
        f"later {100 * counts['m1'] / max(counts['n1'], 1):.1f}  "
        f"all {100 * (counts['m0'] + counts['m1']) / max(moves, 1):.1f}  "
        f"stops at the goal {100 * counts['stop'] / max(counts['nstop'], 1):.1f}  n={moves}"
    )


def judgment_keys(embedder: Any, rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """The unit embeddings of each judgment's goal and option text (rows of `reference_judgments`), each distinct
    text embedded once."""
    goals = sorted({r["goal"] for r in rows})
    texts = sorted({r["text"] for r in rows})
    gi = {g: i for i, g in enumerate(goals)}
    ti = {t: i for i, t in enumerate(texts)}
    gv, tv = embedder.embed(goals), embedder.embed(texts)
    return gv[[gi[r["goal"]] for r in rows]], tv[[ti[r["text"]] for r in rows]]


def split_by_building(episodes: Iterable[Episode]) -> tuple[list[Episode], list[Episode]]:
    """The episodes of one half of the buildings and those of the other, in order: halves fixed by a stable hash
    of the scan id (not Python's salted one), so a study learns in some buildings and decides in others."""
    learn: list[Episode] = []
    decide: list[Episode] = []
    for ep in episodes:
        (learn if zlib.crc32(ep.scan.encode()) % 2 == 0 else decide).append(ep)
    return learn, decide
