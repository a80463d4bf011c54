"""The verbal topological map M_t = G_t ⊕ D ⊕ T ⊕ P ⊕ A: the short-term memory of one episode."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import networkx as nx

from app.core.decision import Decision
from app.core.observation import Observation
from app.core.perception import candidate_lines


def _clip(text: str, limit: int) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1].rstrip() + "…"


def _places(numbers: list[int]) -> str:
    """[3] -> "Place 3"; [1, 4, 6] -> "Places 1, 4, 6"."""
    if len(numbers) == 1:
        return f"Place {numbers[0]}"
    return "Places " + ", ".join(str(n) for n in numbers)


def description_head(description: str, limit: int) -> tuple[str, int]:
    """The part of a description a trajectory entry shows: its first whole lines while they fit in ``limit``
    characters (whitespace collapsed), else the first line clipped; with how many whole lines that is (0 when
    even the first line had to be clipped)."""
    lines = [ln for ln in description.split("\n") if ln.strip()]
    taken: list[str] = []
    for line in lines:
        candidate = " ".join([*taken, " ".join(line.split())])
        if len(candidate) > limit:
            break
        taken.append(" ".join(line.split()))
    if not taken:
        return _clip(lines[0] if lines else "no description", limit), 0
    return " ".join(taken), len(taken)


class VerbalTopologicalMap:
    """Visited nodes, their connections, the frontier (seen but not visited), descriptions and decisions."""

    def __init__(self) -> None:
        self.graph = nx.Graph()
        self.trajectory: list[str] = []
        self.decisions: list[Decision] = []

    # -- building -------------------------------------------------------------------------------------------
    def _ensure(self, node: str) -> dict[str, Any]:
        if node not in self.graph:
            self.graph.add_node(
                node,
                number=self.graph.number_of_nodes(),
                visited=False,
                description=None,
                position=None,
                seen_text=None,
            )
        return self.graph.nodes[node]

    def observe(self, observation: Observation, description: str) -> None:
        """Enter a viewpoint: mark it visited, store D_t, add its candidates to the frontier."""
        here = self._ensure(observation.viewpoint_id)
        here["visited"] = True
        here["description"] = description
        if observation.position is not None:
            here["position"] = list(observation.position)
        if not self.trajectory or self.trajectory[-1] != observation.viewpoint_id:
            self.trajectory.append(observation.viewpoint_id)
        for line, cand in zip(candidate_lines(observation), observation.candidates, strict=True):
            node = self._ensure(cand.viewpoint_id)
            if cand.position is not None and node["position"] is None:
                node["position"] = list(cand.position)
            if not node["visited"]:
                node["seen_text"] = line.text or node["seen_text"]
            self.graph.add_edge(observation.viewpoint_id, cand.viewpoint_id)

    def record(self, decision: Decision) -> None:
        """Write the step's <T, P, A> into the map."""
        self.decisions = [d for d in self.decisions if d.step_index != decision.step_index]
        self.decisions.append(decision)
        self.decisions.sort(key=lambda d: d.step_index)

    # -- queries --------------------------------------------------------------------------------------------
    def number(self, node: str) -> int:
        return int(self.graph.nodes[node]["number"])

    def is_visited(self, node: str) -> bool:
        return node in self.graph and bool(self.graph.nodes[node]["visited"])

    def visits(self, node: str) -> int:
        return self.trajectory.count(node)

    def frontier(self) -> list[str]:
        return [n for n, d in self.graph.nodes(data=True) if not d["visited"]]

    def description(self, node: str) -> str | None:
        return self.graph.nodes[node]["description"] if node in self.graph else None

    # -- Ψ(M_t) --------------------------------------------------------------------------------------------
    def encode(self, *, description_chars: int = 240, recent_full: int = 2) -> str:
        """Compact text for the prompt: numbered places, trajectory, connections, frontier, planning."""
        if not self.trajectory:
            return "The map is empty: this is the first step."
        name = {n: f"Place {d['number']}" for n, d in self.graph.nodes(data=True)}
        lines = ["Trajectory: " + " -> ".join(name[n] for n in self.trajectory)]
        lines.append("Connections:")
        for node in dict.fromkeys(self.trajectory):
            nbrs = sorted(self.graph.neighbors(node), key=self.number)
            lines.append(f"  {name[node]}: " + ", ".join(name[n] for n in nbrs))
        lines.append("Visited places:")
        visited = list(dict.fromkeys(self.trajectory))
        for i, node in enumerate(visited):
            limit = 10_000 if i >= len(visited) - recent_full else description_chars
            desc = self.graph.nodes[node]["description"] or "no description"
            lines.append(f"  {name[node]}: {_clip(desc, limit)}")
        frontier = self.frontier()
        if frontier:
            lines.append("Seen but not visited:")
            for node in sorted(frontier, key=self.number):
                seen = self.graph.nodes[node]["seen_text"]
                lines.append(f"  {name[node]}" + (f": {_clip(seen, description_chars)}" if seen else ""))
        if self.decisions:
            last = self.decisions[-1]
            lines.append(f"Previous planning (step {last.step_index}): {_clip(last.planning, 600)}")
        return "\n".join(lines)

    # -- Ψ(M_t) for a prefix cache: an append-only trajectory and a per-step part ----------------------------
    def encode_trajectory(self, *, description_chars: int = 240, pending: str | None = None) -> str:
        """One entry per decided step, oldest first: the place, what was seen there (its first visit only; the
        first lines of its description that fit in ``description_chars``), its exits and the move taken. An
        entry depends only on what was known when its step was decided (place numbers, the place's description,
        its neighbours, the recorded action), so the text only ever grows: consecutive prompts share it as a
        prefix. With ``pending``, the current (undecided) step gets its entry too, ending in "then: <pending>":
        the next step's prompt repeats that entry up to "then:"."""
        name = {n: f"Place {d['number']}" for n, d in self.graph.nodes(data=True)}
        entries: list[str] = []
        first_step: dict[str, int] = {}

        def head(step_index: int, node: str) -> str:
            text = f"Step {step_index + 1} at {name[node]}"
            if node in first_step:
                return text + f" (visited before, at step {first_step[node] + 1})"
            first_step[node] = step_index
            desc = self.graph.nodes[node]["description"] or "no description"
            text += f": {description_head(desc, description_chars)[0]}"
            exits = sorted(self.number(n) for n in self.graph.neighbors(node))
            if exits:
                text += f"\n  exits: {_places(exits)}"
            return text

        for d in self.decisions:
            node = d.viewpoint_id
            if node not in self.graph:
                continue
            action = d.action
            if action.type == "stop":
                move = "stopped"
            elif action.viewpoint_id in name:
                move = f"moved to {name[str(action.viewpoint_id)]}"
            else:
                move = f"moved to {action.viewpoint_id}"
            entries.append(f"{head(d.step_index, node)}\n  then: {move}")
        if pending is not None and self.trajectory:
            step_index = self.decisions[-1].step_index + 1 if self.decisions else 0
            entries.append(f"{head(step_index, self.trajectory[-1])}\n  then: {pending}")
        return "\n".join(entries)

    def encode_frontier(self, exclude: Collection[str] = ()) -> str:
        """The places seen but not visited (less ``exclude``, e.g. the current options), grouped by the visited
        places they are next to (changes each step)."""
        frontier = [n for n in self.frontier() if n not in exclude]
        if not frontier:
            return "none"
        groups: dict[tuple[int, ...], list[int]] = {}
        for node in sorted(frontier, key=self.number):
            near = tuple(sorted(self.number(n) for n in self.graph.neighbors(node) if self.is_visited(n)))
            groups.setdefault(near, []).append(self.number(node))
        parts = []
        for near, nodes in groups.items():
            where = _places(list(near)) if near else "no visited place"
            parts.append(f"{_places(nodes)} (next to {where})")
        return "; ".join(parts)

    def last_planning(self, limit: int = 600) -> str | None:
        """The planning written at the last decided step, clipped."""
        return _clip(self.decisions[-1].planning, limit) if self.decisions else None

    # -- serialisation --------------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """Lossless JSON form (stored in SQL after every step)."""
        return {
            "nodes": [{"id": n, **d} for n, d in self.graph.nodes(data=True)],
            "edges": [[a, b] for a, b in self.graph.edges()],
            "trajectory": list(self.trajectory),
            "decisions": [d.model_dump(mode="json") for d in self.decisions],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> VerbalTopologicalMap:
        vmap = cls()
        for node in data.get("nodes", []):
            attrs = dict(node)
            vmap.graph.add_node(attrs.pop("id"), **attrs)
        vmap.graph.add_edges_from((a, b) for a, b in data.get("edges", []))
        vmap.trajectory = list(data.get("trajectory", []))
        vmap.decisions = [Decision.model_validate(d) for d in data.get("decisions", [])]
        return vmap

    def to_wire(self) -> dict[str, Any]:
        """The contract's GET /map shape."""
        return {
            "nodes": [
                {"id": n, "visited": d["visited"], "description": d["description"], "position": d["position"]}
                for n, d in sorted(self.graph.nodes(data=True), key=lambda item: item[1]["number"])
            ],
            "edges": [[a, b] for a, b in self.graph.edges()],
            "trajectory": list(self.trajectory),
            "decisions": [
                {
                    "step_index": d.step_index,
                    "viewpoint_id": d.viewpoint_id,
                    "thinking": d.thinking,
                    "planning": d.planning,
                    "action": d.action.wire(),
                }
                for d in self.decisions
            ],
        }
