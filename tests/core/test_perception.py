"""Perception text and angle helpers: egocentric directions from absolute (Matterport) headings."""

from __future__ import annotations

import math

import pytest

from app.core.geometry import (
    direction_word,
    elevation_to,
    elevation_word,
    heading_to,
    relative_heading,
    wrap_angle,
)
from app.core.observation import Candidate, Observation
from app.core.perception import CandidateLine, candidate_line, candidate_lines, has_images, scene_description
from tests import factories as make

# -- geometry ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),  # the interval is (-pi, pi]: -pi maps to +pi
        (3 * math.pi, math.pi),
        (2 * math.pi, 0.0),
        (-3 * math.pi / 2, math.pi / 2),
        (3 * math.pi / 2, -math.pi / 2),
        (7.0, 7.0 - 2 * math.pi),
        (-7.0, -7.0 + 2 * math.pi),
    ],
)
def test_wrap_angle_maps_into_half_open_interval(angle: float, expected: float) -> None:
    got = wrap_angle(angle)
    assert got == pytest.approx(expected, abs=1e-12)
    assert -math.pi < got <= math.pi


def test_relative_heading_positive_is_right_and_wraps_through_north() -> None:
    # agent faces east (pi/2); a target to the south (pi) is 90 degrees to the right
    assert relative_heading(math.pi, math.pi / 2) == pytest.approx(math.pi / 2)
    # agent faces north (0); target slightly west of north (2pi - 0.1) is 0.1 rad to the left
    assert relative_heading(2 * math.pi - 0.1, 0.0) == pytest.approx(-0.1)
    # agent faces 6.2 rad; target at 0.1 rad is just to the right (crossing 0)
    assert relative_heading(0.1, 6.2) == pytest.approx(0.1 + 2 * math.pi - 6.2)


@pytest.mark.parametrize(
    ("deg", "word"),
    [
        (0, "front"),
        (22.5, "front"),
        (-22.5, "front"),
        (23, "front-right"),
        (67.5, "front-right"),
        (68, "right"),
        (90, "right"),
        (112.5, "right"),
        (113, "back-right"),
        (157.5, "back-right"),
        (158, "behind"),
        (180, "behind"),
        (-23, "front-left"),
        (-67.5, "front-left"),
        (-68, "left"),
        (-112.5, "left"),
        (-113, "back-left"),
        (-157.5, "back-left"),
        (-158, "behind"),
    ],
)
def test_direction_word_sectors(deg: float, word: str) -> None:
    assert direction_word(math.radians(deg)) == word


@pytest.mark.parametrize(
    ("elevation", "word"),
    [(0.0, None), (0.2, None), (-0.2, None), (0.21, "up"), (-0.21, "down"), (1.0, "up")],
)
def test_elevation_word(elevation: float, word: str | None) -> None:
    assert elevation_word(elevation) == word


def test_heading_and_elevation_between_positions_follow_matterport_convention() -> None:
    origin = (0.0, 0.0, 0.0)
    assert heading_to(origin, (0.0, 5.0, 0.0)) == pytest.approx(0.0)  # +y is heading 0
    assert heading_to(origin, (5.0, 0.0, 0.0)) == pytest.approx(math.pi / 2)  # +x is to the right
    assert heading_to(origin, (-5.0, 0.0, 0.0)) == pytest.approx(3 * math.pi / 2)  # in [0, 2pi)
    assert heading_to(origin, (0.0, -5.0, 0.0)) == pytest.approx(math.pi)
    assert elevation_to(origin, (3.0, 4.0, 5.0)) == pytest.approx(math.pi / 4)
    assert elevation_to(origin, (1.0, 0.0, -1.0)) == pytest.approx(-math.pi / 4)


# -- candidate lines -----------------------------------------------------------------------------------------


def _obs(heading: float, candidates: list[Candidate]) -> Observation:
    return make.observation("here", heading=heading, candidates=candidates)


def test_candidate_lines_are_relative_to_agent_heading() -> None:
    h = math.pi / 2  # facing +x
    obs = _obs(
        h,
        [
            make.candidate("fr", h + 0.6, text="a door"),
            make.candidate("fl", h - 0.6),
            make.candidate("f", h),
            make.candidate("r", h + math.pi / 2),
            make.candidate("l", 0.0),  # north while facing east: left
            make.candidate("b", h + math.pi),
            make.candidate("br", h + math.radians(135)),
            make.candidate("bl", h - math.radians(135)),
        ],
    )
    lines = candidate_lines(obs)
    assert [ln.viewpoint_id for ln in lines] == ["fr", "fl", "f", "r", "l", "b", "br", "bl"]  # listed order
    assert [ln.direction for ln in lines] == [
        "front-right",
        "front-left",
        "front",
        "right",
        "left",
        "behind",
        "back-right",
        "back-left",
    ]
    assert lines[0].relative_heading == pytest.approx(0.6)
    assert lines[1].relative_heading == pytest.approx(-0.6)
    assert lines[4].relative_heading == pytest.approx(-math.pi / 2)


def test_same_absolute_candidate_changes_side_when_agent_turns() -> None:
    cand = make.candidate("c", 1.0)
    assert candidate_line(cand, 0.0).direction == "front-right"
    assert candidate_line(cand, 2.0).direction == "front-left"
    assert candidate_line(cand, 1.0 + math.pi).direction == "behind"


def test_candidate_line_fields_from_candidate() -> None:
    cand = make.candidate("vp9", -0.61, elevation=0.35, distance=1.234, text="  a staircase  ")
    line = candidate_line(cand, 0.0)
    assert line == CandidateLine(
        viewpoint_id="vp9",
        relative_heading=pytest.approx(-0.61),
        direction="front-left",
        vertical="up",
        distance=1.234,
        text="a staircase",
    )
    assert candidate_line(make.candidate("x", 0.0, text=None), 0.0).text == ""


def test_render_format_full() -> None:
    line = CandidateLine("vp", math.radians(-35), "front-left", "up", 1.2, "a staircase with a wooden rail")
    assert line.render() == "front-left 35°, up, 1.2 m: a staircase with a wooden rail"


def test_render_rounds_degrees_and_distance_and_omits_missing_parts() -> None:
    assert (
        CandidateLine("vp", math.radians(44.6), "front-right", None, 3.25, "").render()
        == "front-right 45°, 3.2 m"
    )
    assert CandidateLine("vp", 0.0, "front", None, None, "a hall").render() == "front 0°: a hall"
    assert (
        CandidateLine("vp", math.pi, "behind", "down", None, "stairs").render() == "behind 180°, down: stairs"
    )
    assert CandidateLine("vp", -1.0, "front-left", None, 0.04, "x").render() == "front-left 57°, 0.0 m: x"


def test_render_of_candidate_built_from_observation() -> None:
    obs = _obs(
        math.pi / 2,
        [make.candidate("c", math.pi / 2 + 0.6, elevation=-0.3, distance=2.0, text="stairs down")],
    )
    assert candidate_lines(obs)[0].render() == "front-right 34°, down, 2.0 m: stairs down"


# -- scene description -------------------------------------------------------------------------------------


def test_scene_description_combines_description_views_and_objects() -> None:
    obs = make.observation(
        "v",
        heading=math.pi,  # facing -y
        description="  a hallway with an arched door ",
        views=[
            make.view(math.pi, " a bathroom with a tub "),  # straight ahead
            make.view(0.0, "a front door"),  # behind
            make.view(math.pi / 2, None),  # no caption: skipped
            make.view(3 * math.pi / 2, "a kitchen"),  # west while facing south: right
        ],
        objects=[
            make.seen_object("sofa", distance=3.0),
            make.seen_object("lamp", distance=1.0),
            make.seen_object("rug"),  # unknown distance sorts last
            make.seen_object("sofa", distance=0.5),  # duplicate name listed once (at its nearest rank)
        ],
    )
    assert scene_description(obs) == (
        "a hallway with an arched door\n"
        "front: a bathroom with a tub\n"
        "behind: a front door\n"
        "right: a kitchen\n"
        "nearby objects: sofa, lamp, rug"
    )


def test_scene_description_limits_views_and_objects() -> None:
    obs = make.observation(
        "v",
        views=[make.view(0.0, f"view {i}") for i in range(5)],
        objects=[make.seen_object(f"obj{i}", distance=float(i)) for i in range(5)],
    )
    text = scene_description(obs, max_views=2, max_objects=3)
    assert text.splitlines() == ["front: view 0", "front: view 1", "nearby objects: obj0, obj1, obj2"]


def test_scene_description_empty_observation() -> None:
    assert scene_description(make.observation("v")) == "no description available"
    assert (
        scene_description(make.observation("v", views=[make.view(text=None)])) == "no description available"
    )


def test_whitespace_only_description_falls_back() -> None:
    # regression: a whitespace-only description used to give D_t = "" instead of the fallback
    assert scene_description(make.observation("v", description="   ")) == "no description available"


def test_whitespace_only_view_caption_is_skipped() -> None:
    # regression: a whitespace-only caption used to emit an empty line "front: "
    obs = make.observation("v", description="a hall", views=[make.view(0.0, "   ")])
    assert scene_description(obs) == "a hall"


def test_has_images() -> None:
    assert not has_images(make.observation("v", views=[make.view(0.0, "t")]))
    assert has_images(make.observation("v", views=[make.view(text=None, image="aGVsbG8=")]))
    assert has_images(
        make.observation("v", candidates=[make.candidate("c", 0.0, image="data:image/jpeg;base64,/9j/")])
    )
    assert not has_images(make.observation("v", candidates=[make.candidate("c", 0.0)]))
