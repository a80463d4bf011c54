"""R2RTextWorld against the raw files in the shared data folder (skipped when the data is absent)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from app.core.metrics import OutcomeEvaluator
from app.core.navgraph import NavigationGraph
from app.core.observation import Observation
from app.sim.r2r import R2RTextWorld, clean_object_name, sector_of
from app.sim.world import NavigationWorld

pytestmark = pytest.mark.data

SCAN = "2azQ1b91cZZ"  # a val_unseen scan: 215 viewpoints, all included, 531 edges
RAW_SCAN = (
    "29hnd4uzFmX"  # 143 viewpoints of which 102 are included; 227 unobstructed pairs touch excluded ones
)


@pytest.fixture(scope="module")
def world(data_dir: Path) -> R2RTextWorld:
    return R2RTextWorld(data_dir)


def raw(data_dir: Path, *parts: str) -> object:
    with (data_dir.joinpath(*parts)).open() as fh:
        return json.load(fh)


def test_missing_data_dir_names_path_and_setting(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="SEVLN_DATA_DIR") as err:
        R2RTextWorld(missing)
    assert str(missing) in str(err.value)


def test_is_a_navigation_world(world: R2RTextWorld) -> None:
    assert isinstance(world, NavigationWorld)


def test_episode_counts_and_ids(world: R2RTextWorld) -> None:
    counts = {
        "r2r:val_unseen": 2349,
        "r2r:val_seen": 1021,
        "r2r:train": 14039,  # 4,661 paths x 3 + 14 paths with a 4th instruction
        "r2r:test": 4173,
        "mapgpt72": 216,
        "reverie:val_unseen": 3521,
        "reverie:val_seen": 1423,
    }
    for split, n in counts.items():
        episodes = world.episodes(split)
        assert len(episodes) == n, split
        assert len({e.id for e in episodes}) == n, f"{split} ids are not unique"
        assert all(e.dataset == split and e.instruction == e.instruction.strip() for e in episodes)
    first = world.episodes("r2r:val_unseen", limit=3)
    assert [e.id for e in first] == ["4332_0", "4332_1", "4332_2"]
    assert first[0].instruction == "Walk to the other end of the lobby and wait near the exit."
    assert first[0].scan == "8194nk5LbLH" and first[0].heading == pytest.approx(4.055)
    assert first[0].distance == pytest.approx(10.86) and first[0].path_id == 4332
    assert first[0].target_viewpoints == frozenset()
    mapgpt = world.episodes("mapgpt72")
    assert mapgpt[0].id == "6250_2" and mapgpt[0].scan == "VLzqgDo317F"
    assert len({e.scan for e in mapgpt}) == 72
    assert world.episodes("r2r:test", limit=1)[0].distance is None
    assert world.episodes("reverie:val_unseen", limit=1)[0].id == "4634_215_0"
    assert world.episodes("r2r:val_seen", limit=0) == []
    with pytest.raises(ValueError, match="unknown split"):
        world.episodes("r2r:val_unknown")
    with pytest.raises(ValueError, match="limit"):
        world.episodes("mapgpt72", limit=-1)


@pytest.mark.parametrize("split", ["r2r:val_unseen", "r2r:val_seen", "mapgpt72", "reverie:val_unseen"])
def test_reference_paths_are_walks(world: R2RTextWorld, split: str) -> None:
    off_shortest: set[str] = set()
    for ep in world.episodes(split):
        graph = world.graph(ep.scan)
        assert len(ep.path) >= 2
        for a, b in zip(ep.path, ep.path[1:], strict=False):
            assert b in graph.neighbours(a), f"{ep.id}: {a} -> {b} is not an edge"
        length = graph.path_length(ep.path)
        assert ep.distance == pytest.approx(length, abs=0.01), ep.id  # `distance` is the path's own length
        geodesic = graph.distance(ep.start, ep.goal)
        assert geodesic <= length + 1e-6
        if geodesic < length - 1e-6:
            off_shortest.add(ep.scan)
    # On today's connectivity a few val_unseen paths in two scans are no longer the shortest (graph edges
    # were added after R2R was generated); everywhere else the reference path is a shortest path.
    assert off_shortest <= {"QUCTc6BB5sX", "X7HyMhZNoso"}


def test_graph_matches_raw_connectivity(world: R2RTextWorld, data_dir: Path) -> None:
    entries = raw(data_dir, "connectivity", f"{RAW_SCAN}_connectivity.json")
    assert isinstance(entries, list)
    included = {e["image_id"]: e for e in entries if e["included"]}
    edges = {
        frozenset((a["image_id"], b["image_id"]))
        for i, a in enumerate(entries)
        for j, b in enumerate(entries)
        if i < j and a["included"] and b["included"] and (a["unobstructed"][j] or b["unobstructed"][i])
    }
    graph = world.graph(RAW_SCAN)
    assert len(entries) == 143
    assert graph.graph.number_of_nodes() == len(included) == 102
    assert graph.graph.number_of_edges() == len(edges) == 256
    assert {frozenset(e) for e in graph.graph.edges()} == edges
    vp, entry = next(iter(included.items()))
    assert graph.position(vp) == (entry["pose"][3], entry["pose"][7], entry["pose"][11])


def test_graph_totals_over_all_scans(world: R2RTextWorld) -> None:
    scans = world.scans()
    assert len(scans) == 90
    nodes = sum(world.graph(s).graph.number_of_nodes() for s in scans)
    edges = sum(world.graph(s).graph.number_of_edges() for s in scans)
    assert (nodes, edges) == (10567, 21468)


def test_environment_wire_round_trips(world: R2RTextWorld) -> None:
    wire = world.environment_wire(SCAN)
    assert (
        len(wire["nodes"]) == 215
        and len(wire["edges"]) == 531
        and set(wire["nodes"][0]) == {"id", "position"}
    )
    rebuilt = NavigationGraph.from_wire(wire["nodes"], wire["edges"])
    graph = world.graph(SCAN)
    a, b = wire["nodes"][0]["id"], wire["nodes"][-1]["id"]
    assert rebuilt.distance(a, b) == pytest.approx(graph.distance(a, b))


def test_candidates_agree_with_geometry(world: R2RTextWorld) -> None:
    graph = world.graph(SCAN)
    for vp in graph.graph.nodes:
        obs = world.observe(SCAN, vp, 0.0)
        ids = [c.viewpoint_id for c in obs.candidates]
        assert ids == sorted(graph.neighbours(vp))
        here = graph.position(vp)
        for cand in obs.candidates:
            there = graph.position(cand.viewpoint_id)
            expected = math.atan2(there[0] - here[0], there[1] - here[1]) % (2 * math.pi)
            assert abs(math.remainder(cand.heading - expected, 2 * math.pi)) < 1e-4
            assert cand.distance == pytest.approx(math.dist(here, there), abs=1e-4)
            horizontal = math.hypot(there[0] - here[0], there[1] - here[1])
            assert cand.elevation == pytest.approx(math.atan2(there[2] - here[2], horizontal), abs=1e-4)
            assert cand.position == there
            assert world.heading_after_move(SCAN, vp, cand.viewpoint_id) == cand.heading


def test_candidate_text_is_the_current_viewpoints_sector_caption(world: R2RTextWorld, data_dir: Path) -> None:
    captions = raw(data_dir, "navgpt_observations", "observations_list_summarized", f"{SCAN}.json")
    assert isinstance(captions, dict)
    checked = 0
    for vp in world.graph(SCAN).graph.nodes:
        for cand in world.observe(SCAN, vp, 1.0).candidates:
            sector = int(math.degrees(cand.heading % (2 * math.pi)) // 45) % 8
            caption = captions[vp][sector]  # from where the robot stands, never the candidate's own captions
            head, _, objects = (cand.text or "").partition("; objects: ")
            assert head == (caption.rstrip(" .") if objects else caption)
            checked += 1
    assert checked == 2 * world.graph(SCAN).graph.number_of_edges()


def test_candidate_objects_are_near_its_heading(world: R2RTextWorld, data_dir: Path) -> None:
    objects = raw(data_dir, "navgpt_observations", "objects_list", f"{SCAN}.json")
    assert isinstance(objects, dict)
    with_objects = 0
    for vp in world.graph(SCAN).graph.nodes:
        for cand in world.observe(SCAN, vp, 0.0).candidates:
            _, _, listed = (cand.text or "").partition("; objects: ")
            if not listed:
                continue
            with_objects += 1
            near = {
                clean_object_name(name)
                for sector in objects[vp]
                for name, o in sector.items()
                if abs(math.remainder(math.radians(o["heading"]) - cand.heading, 2 * math.pi))
                <= math.radians(30)
            }
            assert set(listed.split(", ")) <= near
    assert with_objects > 50


def test_observation_content(world: R2RTextWorld, data_dir: Path) -> None:
    vp = "79ebcbcb26e74cafbe9c34e4f1528ca3"
    obs = world.observe(SCAN, vp, 2.5)
    assert Observation.model_validate(obs.model_dump()) == obs
    assert obs.viewpoint_id == vp and obs.heading == 2.5 and obs.elevation == 0.0
    assert obs.position == world.graph(SCAN).position(vp)
    summaries = raw(data_dir, "navgpt_observations", "observations_summarized", f"{SCAN}_summarized.json")
    captions = raw(data_dir, "navgpt_observations", "observations_list_summarized", f"{SCAN}.json")
    assert isinstance(summaries, dict) and isinstance(captions, dict)
    assert obs.description == summaries[vp]
    assert [v.text for v in obs.views] == captions[vp]
    assert [round(math.degrees(v.heading), 6) for v in obs.views] == [i * 45 + 22.5 for i in range(8)]
    # objects_list lists this light once per sector it spans (197.91, 229.66, 262.92 deg, all 1.34 m): one object
    assert [(o.name, o.distance) for o in obs.objects] == [("light", 1.34)]
    light = obs.objects[0].heading
    assert light is not None and math.degrees(light) == pytest.approx(229.9, abs=0.5)
    again = world.observe(SCAN, vp, -1.0)
    assert again.heading == -1.0 and again.candidates == obs.candidates
    again.candidates.clear()  # the cache hands out fresh lists
    assert world.observe(SCAN, vp, 0.0).candidates == obs.candidates


def test_object_names_are_cleaned() -> None:
    assert clean_object_name("chair_2") == "chair"
    assert clean_object_name("sofa chair ") == "sofa chair"
    assert clean_object_name("object / camera? _1") == "object / camera?"
    assert sector_of(math.radians(44.9)) == 0 and sector_of(math.radians(45.0)) == 1
    assert sector_of(math.radians(-10.0)) == 7


def test_invalid_lookups_raise(world: R2RTextWorld) -> None:
    with pytest.raises(ValueError, match="unknown scan"):
        world.graph("notAScan")
    with pytest.raises(ValueError, match="not an included viewpoint"):
        world.observe(SCAN, "ghost", 0.0)
    with pytest.raises(ValueError, match="finite"):
        world.observe(SCAN, "79ebcbcb26e74cafbe9c34e4f1528ca3", math.nan)
    vp = "79ebcbcb26e74cafbe9c34e4f1528ca3"
    far = next(
        v for v in world.graph(SCAN).graph.nodes if v != vp and v not in world.graph(SCAN).neighbours(vp)
    )
    with pytest.raises(ValueError, match="not a navigable neighbour"):
        world.heading_after_move(SCAN, vp, far)


@pytest.mark.parametrize("split", ["reverie:val_unseen", "reverie:val_seen"])
def test_reverie_targets_nonempty_and_reachable(world: R2RTextWorld, split: str) -> None:
    for ep in world.episodes(split):
        graph = world.graph(ep.scan)
        assert ep.target_viewpoints, f"{ep.id} has no target viewpoint"
        assert ep.goal in ep.target_viewpoints
        assert all(t in graph and math.isfinite(graph.distance(ep.start, t)) for t in ep.target_viewpoints)


def test_reverie_targets_match_bboxes(world: R2RTextWorld, data_dir: Path) -> None:
    ep = world.episodes("reverie:val_unseen", limit=1)[0]
    bboxes = raw(data_dir, "reverie", "BBoxes.json")
    assert isinstance(bboxes, dict)
    expected = {
        key.split("_", 1)[1] for key, objs in bboxes.items() if key.startswith(ep.scan) and "215" in objs
    }
    assert ep.target_viewpoints == expected and len(expected) == 3
    assert world.target_viewpoints(ep.scan, 215) == expected


def test_reference_paths_score_perfectly(world: R2RTextWorld) -> None:
    for ep in world.episodes("mapgpt72", limit=12) + world.episodes("reverie:val_unseen", limit=6):
        ev = OutcomeEvaluator(world.graph(ep.scan))
        m = ev.evaluate(ep.path, ep.path)
        assert (m.ne, m.sr, m.spl, m.ndtw, m.cls) == (0.0, 1.0, 1.0, 1.0, 1.0)
        if ep.target_viewpoints:
            assert ev.evaluate_reverie(ep.path, ep.path, ep.target_viewpoints).sr == 1.0


def test_observe_after_warm_up_answers_from_its_cache_as_it_did_at_first(world: R2RTextWorld) -> None:
    """The per-viewpoint cache changes nothing but the cost (how fast is the benchmark's business): a second
    observe at a new heading is the first one turned, with the same candidates and texts."""
    episodes = world.episodes("r2r:val_unseen", limit=50)
    calls = [(ep.scan, vp) for ep in episodes for vp in ep.path]
    first = [world.observe(scan, vp, 0.0) for scan, vp in calls]
    again = [world.observe(scan, vp, 0.0) for scan, vp in calls]
    assert again == first
    turned = [world.observe(scan, vp, 1.0) for scan, vp in calls]
    for a, b in zip(first, turned, strict=True):
        assert [c.viewpoint_id for c in a.candidates] == [c.viewpoint_id for c in b.candidates]
        assert [c.text for c in a.candidates] == [c.text for c in b.candidates]
        assert b.heading == 1.0
