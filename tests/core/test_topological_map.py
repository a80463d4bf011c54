"""VerbalTopologicalMap: visited places, frontier, decisions, the verbal encoding and its JSON form."""

from __future__ import annotations

import math

from app.core.decision import Decision
from app.core.observation import Observation
from app.core.topological_map import VerbalTopologicalMap
from tests import factories as make


def _obs(vp: str, cands: list[tuple[str, float, str]], heading: float = 0.0) -> Observation:
    return make.observation(
        vp,
        heading=heading,
        position=(0.0, 0.0, 1.5),
        description=f"room at {vp}",
        candidates=[make.candidate(c, h, distance=2.0, text=t) for c, h, t in cands],
    )


def _decision(step: int, vp: str, target: str | None) -> Decision:
    return make.decision(step, vp, target, thinking=f"t{step}", planning=f"p{step}")


def test_map_tracks_visited_frontier_and_decisions() -> None:
    m = VerbalTopologicalMap()
    m.observe(_obs("a", [("b", 0.0, "a hall"), ("c", math.pi, "a bathroom")]), "start room")
    m.record(_decision(0, "a", "b"))
    m.observe(_obs("b", [("a", math.pi, "back"), ("d", 0.5, "a kitchen")]), "hall room")
    m.record(_decision(1, "b", "d"))
    assert m.trajectory == ["a", "b"]
    assert sorted(m.frontier()) == ["c", "d"]
    assert m.is_visited("a") and not m.is_visited("c")
    assert m.number("a") == 0 and m.number("c") == 2 and m.number("d") == 3
    text = m.encode()
    assert "Trajectory: Place 0 -> Place 1" in text
    assert "Place 0: Place 1, Place 2" in text
    assert "Place 2: a bathroom" in text  # frontier keeps what was seen from where the agent stood
    assert "Previous planning (step 1): p1" in text


def test_map_json_round_trip_is_lossless() -> None:
    m = VerbalTopologicalMap()
    m.observe(_obs("a", [("b", 0.0, "a hall")]), "start")
    m.record(_decision(0, "a", "b"))
    again = VerbalTopologicalMap.from_json(m.to_json())
    assert again.to_json() == m.to_json()
    assert again.encode() == m.encode()
    wire = again.to_wire()
    assert wire["trajectory"] == ["a"]
    assert wire["decisions"][0]["action"] == {"type": "move", "viewpoint_id": "b"}
    assert {n["id"] for n in wire["nodes"]} == {"a", "b"}
    assert wire["nodes"][0]["position"] == [0.0, 0.0, 1.5]


def test_recording_the_same_step_twice_replaces_it() -> None:
    m = VerbalTopologicalMap()
    m.observe(_obs("a", [("b", 0.0, "x")]), "start")
    m.record(_decision(0, "a", "b"))
    m.record(_decision(0, "a", None))
    assert len(m.decisions) == 1 and m.decisions[0].action.type == "stop"


def test_empty_map_encoding() -> None:
    assert "first step" in VerbalTopologicalMap().encode()


def test_view_label_keeps_whole_clauses_and_drops_stock_openings() -> None:
    from app.core.topological_map import view_label

    text = "The scene depicts a lobby with couches, a coffee table and a fireplace, under a wooden ceiling."
    assert (
        view_label(text, 80) == "lobby with couches, a coffee table and a fireplace, under a wooden ceiling"
    )
    assert view_label(text, 50) == "lobby with couches, a coffee table and a fireplace"
    assert view_label(text, 30) == "lobby with couches"
    # a first clause longer than the limit is cut at a word, never after a dangling "of the"
    assert view_label("A wall with a picture of the Golden Gate Bridge", 30) == "wall with a picture"
    assert view_label("An attic", 30) == "attic"


def _two_places() -> VerbalTopologicalMap:
    m = VerbalTopologicalMap()
    start = make.observation(
        "a",
        description="a hall",
        views=[make.view(0.0, "a doorway to a kitchen, a fridge"), make.view(1.6, "a window")],
        candidates=[
            make.candidate("b", 0.1, distance=2.0, text="a doorway to a kitchen, a fridge; objects: fridge"),
            make.candidate("c", 3.0, distance=1.0, text="a closet"),
        ],
    )
    from app.core.perception import scene_description

    m.observe(start, scene_description(start))
    m.record(_decision(0, "a", "b"))
    return m


def test_trajectory_entries_come_from_what_was_seen_on_arriving() -> None:
    m = _two_places()
    entry = m.encode_trajectory()
    assert entry == (
        "Step 1 at Place 0: a hall\n"
        "  front: doorway to a kitchen, a fridge (to Place 1)\n"
        "  right: window\n"
        "  behind: closet (to Place 2)\n"
        "  then: moved to Place 1"
    )
    # stored with the map (SQL between steps), and not rewritten by a later visit facing elsewhere
    again = VerbalTopologicalMap.from_json(m.to_json())
    assert again.encode_trajectory() == entry
    again.observe(
        _obs("a", [("b", 2.0, "a doorway to a kitchen")], heading=2.0), "a hall, seen the other way"
    )
    assert again.encode_trajectory() == entry


def test_a_map_stored_before_arrivals_were_kept_still_renders() -> None:
    data = _two_places().to_json()
    for node in data["nodes"]:
        node.pop("arrival", None)
    old = VerbalTopologicalMap.from_json(data)
    assert old.encode_trajectory().startswith("Step 1 at Place 0: a hall front: a doorway to a kitchen")
    assert "\n  exits: Places 1, 2\n  then: moved to Place 1" in old.encode_trajectory()
    assert not old.views_in_entry("a")
