"""Outcome evaluator: hand-computed metric values on small graphs."""

from __future__ import annotations

import math

import pytest

from app.core.metrics import UNREACHABLE_DISTANCE, EpisodeMetrics, OutcomeEvaluator, summarize
from app.core.navgraph import NavigationGraph


def line_graph(n: int = 6, spacing: float = 2.0) -> NavigationGraph:
    """n0 - n1 - ... on the x axis, `spacing` metres apart."""
    positions = {f"n{i}": (spacing * i, 0.0, 0.0) for i in range(n)}
    return NavigationGraph(positions, [(f"n{i}", f"n{i + 1}") for i in range(n - 1)])


def square_graph() -> NavigationGraph:
    """A 3 m square A(0,0) B(3,0) C(3,3) D(0,3), edges along its sides only, plus an isolated node Z."""
    positions = {"A": (0.0, 0.0, 0.0), "B": (3.0, 0.0, 0.0), "C": (3.0, 3.0, 0.0), "D": (0.0, 3.0, 0.0)}
    positions["Z"] = (50.0, 50.0, 0.0)
    return NavigationGraph(positions, [("A", "B"), ("B", "C"), ("C", "D"), ("D", "A")])


def test_reference_path_scores_perfectly() -> None:
    ev = OutcomeEvaluator(line_graph())
    m = ev.evaluate(["n0", "n1", "n2", "n3"], ["n0", "n1", "n2", "n3"])
    assert m.ne == 0.0
    assert (m.sr, m.osr, m.spl, m.ndtw, m.sdtw, m.cls) == (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    assert m.tl == pytest.approx(6.0)


def test_overshoot_passes_goal_and_stops_four_metres_away() -> None:
    ev = OutcomeEvaluator(line_graph())
    m = ev.evaluate(["n0", "n1", "n2", "n3", "n4", "n5"], ["n0", "n1", "n2", "n3"])
    assert m.ne == pytest.approx(4.0)
    assert m.sr == 0.0 and m.osr == 1.0 and m.spl == 0.0 and m.sdtw == 0.0
    assert m.tl == pytest.approx(10.0)
    # DTW: n0..n3 align with zero cost, then n4 (2 m) and n5 (4 m) both align with the goal n3 -> 6.
    assert ev.dtw(["n0", "n1", "n2", "n3", "n4", "n5"], ["n0", "n1", "n2", "n3"]) == pytest.approx(6.0)
    assert m.ndtw == pytest.approx(math.exp(-6.0 / (3.0 * 4)))
    # CLS: full coverage (PC 1), EPL = 6, PL = 10 -> LS = 6 / (6 + 4).
    assert m.cls == pytest.approx(0.6)


def test_success_threshold_is_strict() -> None:
    ev = OutcomeEvaluator(line_graph(spacing=3.0))
    m = ev.evaluate(["n0", "n1"], ["n0", "n1", "n2"])
    assert m.ne == pytest.approx(3.0)
    assert m.sr == 0.0 and m.osr == 0.0


def test_detour_halves_spl() -> None:
    ev = OutcomeEvaluator(square_graph())
    m = ev.evaluate(["A", "B", "A", "D", "C"], ["A", "B", "C"])
    assert m.sr == 1.0 and m.ne == 0.0
    assert m.tl == pytest.approx(12.0)
    assert m.spl == pytest.approx(6.0 / 12.0)
    # DTW by hand, rows P = A B A D C, cols R = A B C (cost = geodesic):
    #   A: 0 3 9 | B: 3 0 3 | A: 3 3 6 | D: 6 9 6 | C: 12 9 6  -> DTW = 6
    assert ev.dtw(["A", "B", "A", "D", "C"], ["A", "B", "C"]) == pytest.approx(6.0)
    assert m.ndtw == pytest.approx(math.exp(-6.0 / 9.0))
    assert m.sdtw == pytest.approx(m.ndtw)
    assert m.cls == pytest.approx(0.5)  # PC 1, EPL 6, PL 12 -> 6 / (6 + 6)


def test_equal_length_alternative_route_keeps_spl() -> None:
    m = OutcomeEvaluator(square_graph()).evaluate(["A", "D", "C"], ["A", "B", "C"])
    assert m.spl == pytest.approx(1.0)
    assert m.ndtw < 1.0  # it did not follow the reference: DTW = d(D, B) = 6 -> exp(-6/9)
    assert m.ndtw == pytest.approx(math.exp(-6.0 / 9.0))


def test_dtw_three_nodes_by_hand() -> None:
    ev = OutcomeEvaluator(line_graph(n=3))
    # cost rows (P = n0, n1) x cols (R = n0, n1, n2): [0, 2, 4], [2, 0, 2]
    # D row 1: 0, 2, 6; row 2: 2, 0, 2  -> DTW = 2
    assert ev.dtw(["n0", "n1"], ["n0", "n1", "n2"]) == pytest.approx(2.0)
    m = ev.evaluate(["n0", "n1"], ["n0", "n1", "n2"])
    assert m.ndtw == pytest.approx(math.exp(-2.0 / 9.0))
    assert m.ne == pytest.approx(2.0) and m.sr == 1.0
    assert m.spl == pytest.approx(1.0)  # l = 4, tl = 2: SPL divides by max(tl, l)
    pc = (1.0 + 1.0 + math.exp(-2.0 / 3.0)) / 3.0
    epl = pc * 4.0
    assert m.cls == pytest.approx(pc * epl / (epl + abs(epl - 2.0)))


def test_consecutive_duplicates_are_ignored() -> None:
    ev = OutcomeEvaluator(line_graph())
    assert ev.evaluate(["n0", "n0", "n1", "n1", "n2"], ["n0", "n1", "n2"]) == ev.evaluate(
        ["n0", "n1", "n2"], ["n0", "n1", "n2"]
    )


def test_agent_that_never_moves_on_one_node_reference() -> None:
    m = OutcomeEvaluator(line_graph()).evaluate(["n2"], ["n2"])
    assert (m.ne, m.sr, m.spl, m.tl, m.ndtw, m.cls) == (0.0, 1.0, 1.0, 0.0, 1.0, 1.0)


def test_unreachable_final_viewpoint_is_clipped() -> None:
    ev = OutcomeEvaluator(square_graph())
    m = ev.evaluate(["A", "Z"], ["A", "B", "C"])
    assert m.ne == UNREACHABLE_DISTANCE
    assert m.sr == 0.0 and m.osr == 0.0
    assert m.tl == pytest.approx(math.hypot(50.0, 50.0))  # straight-line fallback for the disconnected hop
    # DTW aligns (A,A)=0, (A,B)=3, (Z,C)=100 (the unreachable stand-in) -> 103.
    assert m.ndtw == pytest.approx(math.exp(-103.0 / 9.0))
    pc = (1.0 + math.exp(-1.0) + math.exp(-2.0)) / 3.0  # Z covers nothing; A covers A, B, C at 0, 3, 6 m
    epl = pc * 6.0
    assert m.cls == pytest.approx(pc * epl / (epl + abs(epl - math.hypot(50.0, 50.0))))
    summary = summarize([m, ev.evaluate(["A", "B", "C"], ["A", "B", "C"])])
    assert all(math.isfinite(v) for v in summary.values())
    assert summary["ne"] == pytest.approx(UNREACHABLE_DISTANCE / 2)


def test_reverie_success_is_target_membership() -> None:
    ev = OutcomeEvaluator(line_graph())
    targets = {"n2", "n5"}
    hit = ev.evaluate_reverie(["n0", "n1", "n2", "n3", "n4", "n5"], ["n0", "n1", "n2"], targets)
    # n5 is 6 m from the reference goal, yet the target object is within 3 m of it.
    assert hit.sr == 1.0 and hit.osr == 1.0
    assert hit.ne == pytest.approx(6.0)
    assert hit.spl == pytest.approx(4.0 / 10.0)
    passed = ev.evaluate_reverie(["n0", "n1", "n2", "n3"], ["n0", "n1", "n2"], targets)
    assert passed.sr == 0.0 and passed.osr == 1.0 and passed.spl == 0.0
    assert passed.ne == pytest.approx(2.0)  # within 3 m of the goal, still a REVERIE failure
    short = ev.evaluate_reverie(["n0", "n1"], ["n0", "n1", "n2"], targets)
    assert short.sr == 0.0 and short.osr == 0.0
    exact = ev.evaluate_reverie(["n0", "n1", "n2"], ["n0", "n1", "n2"], frozenset({"n2"}))
    assert (exact.sr, exact.spl, exact.ndtw, exact.cls) == (1.0, 1.0, 1.0, 1.0)


def test_invalid_input_raises_with_a_sentence() -> None:
    ev = OutcomeEvaluator(line_graph())
    with pytest.raises(ValueError, match="trajectory is empty"):
        ev.evaluate([], ["n0"])
    with pytest.raises(ValueError, match="reference path is empty"):
        ev.evaluate(["n0"], [])
    with pytest.raises(ValueError, match="'ghost' in the trajectory"):
        ev.evaluate(["n0", "ghost"], ["n0", "n1"])
    with pytest.raises(ValueError, match="'ghost' in the reference path"):
        ev.evaluate(["n0"], ["n0", "ghost"])
    with pytest.raises(ValueError, match="target_viewpoints is empty"):
        ev.evaluate_reverie(["n0"], ["n0"], set())
    with pytest.raises(ValueError, match="not connected"):
        OutcomeEvaluator(square_graph()).evaluate(["A"], ["A", "Z"])
    with pytest.raises(ValueError, match="success_distance"):
        OutcomeEvaluator(line_graph(), success_distance=0.0)


def test_summarize_means_and_scaling() -> None:
    a = EpisodeMetrics(ne=2.0, sr=1.0, osr=1.0, spl=0.5, tl=8.0, ndtw=0.8, sdtw=0.8, cls=0.6)
    b = EpisodeMetrics(ne=6.0, sr=0.0, osr=1.0, spl=0.0, tl=12.0, ndtw=0.4, sdtw=0.0, cls=0.2)
    s = summarize([a, b])
    assert s["episodes"] == 2.0
    assert s["ne"] == pytest.approx(4.0) and s["tl"] == pytest.approx(10.0)
    assert s["sr"] == pytest.approx(50.0) and s["osr"] == pytest.approx(100.0)
    assert s["spl"] == pytest.approx(25.0) and s["ndtw"] == pytest.approx(60.0)
    assert s["sdtw"] == pytest.approx(40.0) and s["cls"] == pytest.approx(40.0)
    assert set(s) == {"episodes", *a.as_dict()}
    with pytest.raises(ValueError, match="zero episodes"):
        summarize([])
