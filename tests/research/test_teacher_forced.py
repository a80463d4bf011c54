"""The teacher-forced judgments the studies (research/) learn from: what reflection's judge writes for an agent on
course, at every place of a reference path."""

from __future__ import annotations

from typing import Any

import numpy as np

from app.sim.synthetic import SyntheticWorld
from research.teacher_forced import reference_judgments, split_by_building


def test_every_place_of_the_reference_path_judges_all_its_options_and_names_at_most_one_the_way() -> None:
    world = SyntheticWorld(seed=0)
    episode = world.episodes("synthetic:test", limit=1)[0]
    rows = reference_judgments(world, [episode])
    graph = world.graph(episode.scan)
    heading, start = episode.heading, 0
    for i, vp in enumerate(episode.path[:-1]):
        options = world.observe(episode.scan, vp, heading).candidates
        place = rows[start : start + len(options)]
        start += len(options)
        assert len(place) == len(options) and all(r["goal"] for r in place)
        ways = [r for r in place if r["y"] == 1]
        # the reference path is a shortest path, so its next step is the option that brings the agent closest
        assert len(ways) == 1, place
        here = graph.distance(vp, episode.goal)
        assert graph.distance(episode.path[i + 1], episode.goal) < here
        heading = world.heading_after_move(episode.scan, vp, episode.path[i + 1])
    assert start == len(rows) and {r["y"] for r in rows} <= {1, 0, -1}


def test_the_building_split_never_puts_one_building_in_both_halves() -> None:
    world = SyntheticWorld(seed=0)
    episodes = world.episodes("synthetic:test")
    learn, decide = split_by_building(episodes)
    assert len(learn) + len(decide) == len(episodes) and learn and decide
    assert not {e.scan for e in learn} & {e.scan for e in decide}


def test_the_studies_import_without_running() -> None:
    """The studies are modules run with `python -m research.…`: importing one runs nothing, and what it uses of
    the product still exists."""
    import research.move_study
    import research.option_study
    import research.stop_study

    assert callable(research.option_study.main) and callable(research.stop_study.main)
    assert callable(research.move_study.main)


def test_the_move_study_records_every_option_of_every_place_it_walks(embedder: Any) -> None:
    """A teacher-forced walk of the move study: one row per listed option at each place before the last, each
    with the policy's numbers (through its `_move` hook) and the option's graph distance to the goal; the
    reference path's next place is the way wherever some option brings the agent closer."""
    from dataclasses import replace

    from app.core.builtin_policy import BuiltinParams
    from research.move_study import FEATURES, RecordingPolicy, labels, places, walk

    world = SyntheticWorld(seed=0)
    episode = world.episodes("synthetic:test", limit=1)[0]
    policy = RecordingPolicy(embedder, replace(BuiltinParams(), walk_on=True))
    rows = np.array([r + [0.0, 1.0] for r in walk(world, episode, policy, teacher=True)])
    k = len(FEATURES)
    assert rows.shape[1] == k + 6
    groups = places(rows)
    assert len(groups) == len(episode.path) - 1
    graph = world.graph(episode.scan)
    heading = episode.heading
    for place, group in enumerate(groups):
        vp = episode.path[place]
        assert len(group) == len(world.observe(episode.scan, vp, heading).candidates)
        heading = world.heading_after_move(episode.scan, vp, episode.path[place + 1])
        assert sorted(rows[group, 2]) == list(range(len(group)))  # the hand-set ranks 0, 1, ...
        way, on_path = labels(rows, group)  # type: ignore[misc]
        assert on_path and rows[group[way], k] == graph.distance(episode.path[place + 1], episode.goal)
