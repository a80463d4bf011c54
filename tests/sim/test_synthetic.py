"""SyntheticWorld: deterministic procedural houses whose instructions agree with their geometry."""

from __future__ import annotations

import math
import re

import pytest

from app.core.metrics import OutcomeEvaluator
from app.core.observation import Observation
from app.sim.synthetic import SyntheticWorld
from app.sim.world import Episode, NavigationWorld

TURN = r"(go straight|turn left|turn right|turn around)"


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(seed=0)


@pytest.fixture(scope="module")
def episodes(world: SyntheticWorld) -> list[Episode]:
    return world.episodes("synthetic:test") + world.episodes("synthetic:train")


def expected_turn(relative: float) -> str:
    """Independent restatement of the instruction convention: within 45 deg is straight, beyond 135 is around."""
    deg = math.degrees(math.remainder(relative, 2 * math.pi))
    if abs(deg) <= 45:
        return "go straight"
    if abs(deg) >= 135:
        return "turn around"
    return "turn right" if deg > 0 else "turn left"


def move_heading(world: SyntheticWorld, scan: str, a: str, b: str) -> float:
    pa, pb = world.graph(scan).position(a), world.graph(scan).position(b)
    return math.atan2(pb[0] - pa[0], pb[1] - pa[1])


def move_slope(world: SyntheticWorld, scan: str, a: str, b: str) -> float:
    pa, pb = world.graph(scan).position(a), world.graph(scan).position(b)
    return math.atan2(pb[2] - pa[2], math.hypot(pb[0] - pa[0], pb[1] - pa[1]))


def test_builds_and_is_a_navigation_world() -> None:
    w = SyntheticWorld(seed=3)
    eps = w.episodes("synthetic:test")
    assert isinstance(w, NavigationWorld)
    assert w.scans() == [f"synth-{i:03d}" for i in range(6)]
    assert len(eps) == 6 * 8 * 3 and len(w.episodes("synthetic:train")) == 6 * 16 * 3


def test_deterministic_for_a_seed(world: SyntheticWorld) -> None:
    again = SyntheticWorld(seed=0)
    assert again.episodes("synthetic:test") == world.episodes("synthetic:test")
    ep = world.episodes("synthetic:test", limit=1)[0]
    assert again.observe(ep.scan, ep.start, 1.0) == world.observe(ep.scan, ep.start, 1.0)
    assert again.environment_wire("synth-002") == world.environment_wire("synth-002")
    other = SyntheticWorld(seed=1)
    assert [e.instruction for e in other.episodes("synthetic:test")] != [
        e.instruction for e in world.episodes("synthetic:test")
    ]


def test_episode_fields_and_splits(world: SyntheticWorld, episodes: list[Episode]) -> None:
    test = world.episodes("synthetic:test")
    train = world.episodes("synthetic:train")
    assert len({e.id for e in episodes}) == len(episodes)
    assert all(e.dataset == "synthetic:test" for e in test) and all(
        e.dataset == "synthetic:train" for e in train
    )
    assert {(e.scan, tuple(e.path)) for e in test}.isdisjoint({(e.scan, tuple(e.path)) for e in train})
    first = world.episodes("synthetic:test", limit=18)
    assert [e.id for e in first[:3]] == ["0_0", "0_1", "0_2"]
    assert {e.scan for e in first} == set(world.scans())  # routes interleave houses
    for i in range(0, len(test), 3):
        trio = test[i : i + 3]
        assert len({e.path_id for e in trio}) == 1 and len({e.instruction for e in trio}) == 3
    assert all(0.0 <= e.heading < 2 * math.pi and e.target_viewpoints == frozenset() for e in episodes)
    with pytest.raises(ValueError, match="unknown split"):
        world.episodes("r2r:val_unseen")


def test_paths_are_shortest_walks_between_rooms(world: SyntheticWorld, episodes: list[Episode]) -> None:
    for ep in episodes:
        graph = world.graph(ep.scan)
        assert 3 <= len(ep.path) <= 10
        for a, b in zip(ep.path, ep.path[1:], strict=False):
            assert b in graph.neighbours(a)
        assert graph.path_length(ep.path) == pytest.approx(graph.distance(ep.start, ep.goal))
        assert ep.distance == pytest.approx(graph.distance(ep.start, ep.goal), abs=0.006)
        assert world.room_of(ep.scan, ep.start) != world.room_of(ep.scan, ep.goal)
        m = OutcomeEvaluator(graph).evaluate(ep.path, ep.path)
        assert (m.sr, m.spl, m.ndtw, m.cls) == (1.0, 1.0, 1.0, 1.0)


def test_instructions_mention_landmarks_of_the_path(world: SyntheticWorld, episodes: list[Episode]) -> None:
    for ep in episodes:
        text = ep.instruction.lower()
        goal_object = world.landmark_at(ep.scan, ep.goal)
        assert goal_object is not None and text.endswith(f"the {goal_object}.")
        for passed in re.findall(r"(?:walk past|go past|pass) the ([a-z -]+?)(?:,| and|\.)", text):
            assert passed in {world.landmark_at(ep.scan, v) for v in ep.path[1:-1]}, ep.instruction
        rooms = {world.room_of(ep.scan, v) for v in ep.path}
        for named in re.findall(r"(?:into|enter|reach) the ([a-z ]+?)(?:,| and|\.| then)", text):
            assert named in rooms, ep.instruction
        sloped = any(
            abs(move_slope(world, ep.scan, a, b)) > 0.2 for a, b in zip(ep.path, ep.path[1:], strict=False)
        )
        assert bool(re.search(r"\bstairs\b", text)) == sloped, ep.instruction


def test_turn_words_agree_with_geometry(world: SyntheticWorld, episodes: list[Episode]) -> None:
    checked = 0
    for ep in episodes:
        text = ep.instruction.lower()
        first = move_heading(world, ep.scan, ep.path[0], ep.path[1])
        assert text.startswith(expected_turn(first - ep.heading)), (ep.heading, ep.instruction)
        cursor, prev = 0, ep.heading
        for a, b in zip(ep.path, ep.path[1:], strict=False):
            h = move_heading(world, ep.scan, a, b)
            room_a, room_b = world.room_of(ep.scan, a), world.room_of(ep.scan, b)
            if room_a != room_b and abs(move_slope(world, ep.scan, a, b)) <= 0.2:
                found = re.compile(rf"{TURN} (?:into|and enter|to reach) the {re.escape(room_b)}\b").search(
                    text, cursor
                )
                assert found is not None, (room_b, ep.instruction)
                assert found.group(1) == expected_turn(h - prev), (room_b, ep.instruction)
                cursor = found.end()
                checked += 1
            prev = h
    assert checked > len(episodes)


def test_stairs_climb_between_floors(world: SyntheticWorld) -> None:
    for scan in world.scans():
        graph = world.graph(scan)
        heights = sorted({round(graph.position(v)[2], 3) for v in graph.graph.nodes})
        assert heights == [1.5, 3.0, 4.5]  # ground floor, mid-flight, upper floor (camera height 1.5 m)
        stairs = [
            (a, b) for a, b in graph.graph.edges() if abs(graph.position(a)[2] - graph.position(b)[2]) > 0.5
        ]
        assert len(stairs) == 2
        for a, b in stairs:
            low, high = sorted((a, b), key=lambda v: graph.position(v)[2])
            up = world.observe(scan, low, 0.0).candidate(high)
            down = world.observe(scan, high, 0.0).candidate(low)
            assert up is not None and down is not None
            assert up.elevation == pytest.approx(math.atan2(1.5, 2.5)) and down.elevation == -up.elevation
            assert (up.text or "").startswith("stairs going up")
            assert (down.text or "").startswith("stairs going down")
        assert {world.room_of(scan, v) for v in graph.graph.nodes if graph.position(v)[2] > 4} >= {"landing"}


def test_observations_validate_and_match_geometry(world: SyntheticWorld) -> None:
    for scan in world.scans():
        graph = world.graph(scan)
        for vp in graph.graph.nodes:
            obs = world.observe(scan, vp, 0.7)
            assert Observation.model_validate(obs.model_dump()) == obs
            assert obs.heading == 0.7 and obs.position == graph.position(vp)
            assert len(obs.views) == 8 and all(v.text for v in obs.views)
            assert [c.viewpoint_id for c in obs.candidates] == sorted(graph.neighbours(vp))
            room = world.room_of(scan, vp)
            assert obs.description is not None and room in obs.description
            here = graph.position(vp)
            for cand in obs.candidates:
                there = graph.position(cand.viewpoint_id)
                expected = math.atan2(there[0] - here[0], there[1] - here[1]) % (2 * math.pi)
                assert cand.heading == pytest.approx(expected)
                assert cand.distance == pytest.approx(math.dist(here, there))
                assert world.heading_after_move(scan, vp, cand.viewpoint_id) == pytest.approx(cand.heading)
                other = world.room_of(scan, cand.viewpoint_id)
                if other != room and abs(cand.elevation) <= 0.2:
                    assert cand.text is not None and cand.text.startswith(f"a doorway into the {other}")
            for obj in obs.objects:
                assert obj.distance is not None and obj.distance < 6.0


def test_invalid_lookups_raise(world: SyntheticWorld) -> None:
    ep = world.episodes("synthetic:test", limit=1)[0]
    with pytest.raises(ValueError, match="unknown scan"):
        world.observe("synth-999", ep.start, 0.0)
    with pytest.raises(ValueError, match="not in"):
        world.observe(ep.scan, "ghost", 0.0)
    with pytest.raises(ValueError, match="not a navigable neighbour"):
        world.heading_after_move(ep.scan, ep.start, ep.goal)
    with pytest.raises(ValueError, match="finite"):
        world.observe(ep.scan, ep.start, math.inf)
    with pytest.raises(ValueError, match="houses"):
        SyntheticWorld(houses=0)
