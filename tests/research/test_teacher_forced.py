"""The teacher-forced judgments the studies (research/) learn from: what reflection's judge writes for an agent on
course, at every place of a reference path."""

from __future__ import annotations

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
    import research.option_study
    import research.stop_study

    assert callable(research.option_study.main) and callable(research.stop_study.main)
