"""Outcome evaluator f_eval: R2R / REVERIE episode metrics (NE, SR, OSR, SPL, TL, nDTW, SDTW, CLS).

Every distance is measured to a place of the reference path (`distance(here, reference_place)`), so scoring an
episode costs one graph search per distinct reference place, the goal's serving NE, SR, OSR and SPL.

Definitions follow Matterport3DSimulator `tasks/R2R/eval.py` (NE, SR, OSR, SPL, TL) and google-research `r4r`
(`dtw.py`, `cls.py`): all distances are geodesic (Dijkstra over the environment graph, edge weight = 3-D
Euclidean distance), and one threshold `success_distance` (3 m) serves success, nDTW and CLS.

Unreachable viewpoints: a geodesic distance of infinity would turn NE (and every mean over episodes) into inf, so
it is replaced by `UNREACHABLE_DISTANCE` (100 m, more than any Matterport3D house is across). That keeps the
episode a clear failure (SR 0, nDTW and CLS ~0) without poisoning averages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence, Set
from dataclasses import asdict, dataclass, fields

from app.core.navgraph import NavigationGraph

UNREACHABLE_DISTANCE = 100.0
RATE_KEYS = ("sr", "osr", "spl", "ndtw", "sdtw", "cls")


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's metrics in natural units: metres for ne/tl, fractions in [0, 1] for the rest."""

    ne: float
    sr: float
    osr: float
    spl: float
    tl: float
    ndtw: float
    sdtw: float
    cls: float

    def as_dict(self) -> dict[str, float]:
        """Plain dict, e.g. for the contract's `metrics` object."""
        return asdict(self)


def _dedupe(path: Sequence[str]) -> list[str]:
    """Drop consecutive repeats: standing still at a viewpoint is not a move."""
    out: list[str] = []
    for node in path:
        if not out or out[-1] != node:
            out.append(node)
    return out


class OutcomeEvaluator:
    """Scores a trajectory against a reference path on one environment graph."""

    def __init__(self, graph: NavigationGraph, success_distance: float = 3.0) -> None:
        if not math.isfinite(success_distance) or success_distance <= 0.0:
            raise ValueError(f"success_distance must be a positive number of metres, got {success_distance}")
        self.graph = graph
        self.success_distance = success_distance

    # -- distances -------------------------------------------------------------------------------------------

    def distance(self, a: str, b: str) -> float:
        """Geodesic distance, with unreachable pairs reported as UNREACHABLE_DISTANCE instead of inf."""
        d = self.graph.distance(a, b)
        return d if math.isfinite(d) else UNREACHABLE_DISTANCE

    def walk_length(self, path: Sequence[str]) -> float:
        """Length of a walk: geodesic between consecutive distinct viewpoints (= the edge length on a walk).

        Neighbours take their edge's length (which is their geodesic distance: edges are straight lines), so
        only a hop between non-neighbours costs a search. Consecutive viewpoints that are not connected at all
        fall back to the straight-line distance, a lower bound of what was travelled, rather than the 100 m
        unreachable stand-in.
        """
        total = 0.0
        for a, b in zip(path, path[1:], strict=False):
            if a == b:
                continue
            edge = self.graph.edge_length(a, b)
            if edge is not None:
                total += edge
                continue
            d = self.graph.distance(a, b)
            total += d if math.isfinite(d) else math.dist(self.graph.position(a), self.graph.position(b))
        return total

    def dtw(self, prediction: Sequence[str], reference: Sequence[str]) -> float:
        """Dynamic time warping cost between two node sequences, cost = geodesic distance (r4r dtw.py)."""
        n, m = len(prediction), len(reference)
        inf = math.inf
        prev = [0.0] + [inf] * m
        for i in range(1, n + 1):
            cur = [inf] * (m + 1)
            p = prediction[i - 1]
            for j in range(1, m + 1):
                best = min(prev[j], cur[j - 1], prev[j - 1])
                cur[j] = self.distance(p, reference[j - 1]) + best
            prev = cur
        return prev[m]

    def ndtw(self, prediction: Sequence[str], reference: Sequence[str]) -> float:
        """Normalised DTW: exp(-DTW / (threshold * |R|))."""
        return math.exp(-self.dtw(prediction, reference) / (self.success_distance * len(reference)))

    def cls(self, prediction: Sequence[str], reference: Sequence[str]) -> float:
        """Coverage weighted by Length Score (Jain et al. 2019, r4r cls.py).

        PC = mean over reference nodes r of exp(-d(r, P) / threshold); EPL = PC * PL(R) (the expected optimal
        length, as in r4r); LS = EPL / (EPL + |EPL - PL(P)|); CLS = PC * LS. When EPL and PL(P) are both 0
        (a one-node reference and an agent that never moved) LS is taken as 1 instead of 0/0.
        """
        coverage = sum(
            math.exp(-min(self.distance(p, r) for p in prediction) / self.success_distance) for r in reference
        ) / len(reference)
        expected = coverage * self.walk_length(reference)
        denominator = expected + abs(expected - self.walk_length(prediction))
        length_score = expected / denominator if denominator > 0.0 else 1.0
        return coverage * length_score

    # -- episodes --------------------------------------------------------------------------------------------

    def _check(self, trajectory: Sequence[str], reference_path: Sequence[str]) -> tuple[list[str], list[str]]:
        if not trajectory:
            raise ValueError("the trajectory is empty: an episode visits at least its start viewpoint")
        if not reference_path:
            raise ValueError("the reference path is empty: it must hold at least the goal viewpoint")
        for name, path in (("trajectory", trajectory), ("reference path", reference_path)):
            for node in path:
                if node not in self.graph:
                    raise ValueError(f"viewpoint {node!r} in the {name} is not in the environment graph")
        reference = _dedupe(reference_path)
        if not math.isfinite(self.graph.distance(reference[0], reference[-1])):
            raise ValueError(
                f"the reference path's start {reference[0]!r} and goal {reference[-1]!r} are not connected "
                "in the environment graph, so SPL and success are undefined"
            )
        return _dedupe(trajectory), reference

    def _score(self, trajectory: list[str], reference: list[str], sr: float, osr: float) -> EpisodeMetrics:
        goal = reference[-1]
        ne = self.distance(trajectory[-1], goal)
        tl = self.walk_length(trajectory)
        shortest = self.distance(reference[0], goal)
        # the walk's edge lengths and the search's distances add the same floats in another order: a shortest walk
        # is 1.0, not 0.9999999999999998
        longest = shortest if math.isclose(tl, shortest, rel_tol=1e-12) else max(tl, shortest)
        spl = sr * shortest / longest if longest > 0.0 else sr
        ndtw = self.ndtw(trajectory, reference)
        return EpisodeMetrics(
            ne=ne,
            sr=sr,
            osr=osr,
            spl=spl,
            tl=tl,
            ndtw=ndtw,
            sdtw=sr * ndtw,
            cls=self.cls(trajectory, reference),
        )

    def evaluate(self, trajectory: list[str], reference_path: list[str]) -> EpisodeMetrics:
        """R2R metrics: success = final viewpoint within `success_distance` (geodesic) of the goal."""
        traj, ref = self._check(trajectory, reference_path)
        goal = ref[-1]
        sr = 1.0 if self.distance(traj[-1], goal) < self.success_distance else 0.0
        osr = 1.0 if any(self.distance(v, goal) < self.success_distance for v in traj) else 0.0
        return self._score(traj, ref, sr, osr)

    def evaluate_reverie(
        self, trajectory: list[str], reference_path: list[str], target_viewpoints: Set[str]
    ) -> EpisodeMetrics:
        """REVERIE metrics: success = the final viewpoint is one of those with the target object within 3 m.

        `target_viewpoints` are the viewpoints whose object list (BBoxes) holds the target objId; OSR asks
        whether any visited viewpoint is one of them. NE, TL, nDTW and CLS are as for R2R.
        """
        traj, ref = self._check(trajectory, reference_path)
        if not target_viewpoints:
            raise ValueError(
                "target_viewpoints is empty: REVERIE success needs the viewpoints near the target"
            )
        for node in target_viewpoints:
            if node not in self.graph:
                raise ValueError(f"target viewpoint {node!r} is not in the environment graph")
        sr = 1.0 if traj[-1] in target_viewpoints else 0.0
        osr = 1.0 if any(v in target_viewpoints for v in traj) else 0.0
        return self._score(traj, ref, sr, osr)


def summarize(metrics: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Means over episodes as reports show them: rates x100, ne/tl in metres, plus the episode count."""
    if not metrics:
        raise ValueError("cannot summarise zero episodes: there is no mean of nothing")
    n = len(metrics)
    out: dict[str, float] = {"episodes": float(n)}
    for field in fields(EpisodeMetrics):
        key = field.name
        scale = 100.0 if key in RATE_KEYS else 1.0
        out[key] = scale * sum(getattr(m, key) for m in metrics) / n
    return out
