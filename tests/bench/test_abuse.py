"""The abuse benchmark's fleet B works at the caps the schemas allow: its graph is as large as an environment may
be and connected, its reference path as long as a finish may send, and the server accepts both."""

from __future__ import annotations

import networkx as nx

from app.core.navgraph import NavigationGraph
from app.services.environments.schemas import MAX_EDGES, MAX_NODES, EnvironmentIn
from app.services.sessions.schemas import FinishIn
from app.services.tasks.schemas import MAX_REFERENCE_PATH
from bench.abuse import AbuseOptions, abuse_markdown, heavy_graph, heavy_path, score_at_caps_ms


def test_the_heavy_graph_and_path_sit_exactly_at_the_caps() -> None:
    nodes, edges = heavy_graph(0)
    assert (len(nodes), len(edges)) == (MAX_NODES, MAX_EDGES)
    EnvironmentIn.model_validate({"nodes": nodes, "edges": edges})  # the schema takes it
    assert len({tuple(sorted(e)) for e in edges}) == MAX_EDGES  # no edge twice
    g = nx.Graph()
    g.add_edges_from(map(tuple, edges))
    assert nx.is_connected(g)
    path = heavy_path()
    assert len(path) == len(set(path)) == MAX_REFERENCE_PATH
    FinishIn.model_validate({"reference_path": path})
    graph = NavigationGraph.from_wire(nodes, edges)
    assert all(p in graph for p in path)
    assert score_at_caps_ms(0) > 0


def test_the_report_says_ok_or_what_failed() -> None:
    d = {"n": 10, "p50": 1.0, "p99": 2.0, "max": 3.0}
    result = {
        "options": AbuseOptions().__dict__,
        "cpu_count": 2,
        "loadavg_before": [1.0, 1.0, 1.0],
        "loadavg_after": [2.0, 2.0, 2.0],
        "scoring_at_caps_ms": [250.0],
        "fleet_a_ms": {k: {p: d for p in ("before", "abuse", "after")} for k in ("step", "create")},
        "fleet_b": {"keyless": {"401": 3}},
        "fleet_b_finish_ms": d,
        "fleet_b_list_ms": d,
        "failures": ["fleet A's step p99 rose"],
        "ok": False,
    }
    text = abuse_markdown(result, "sevln bench abuse")
    assert "| step | abuse | 10 | 1.0 | 2.0 | 3.0 |" in text
    assert text.rstrip().endswith("FAILED: fleet A's step p99 rose")
