"""The verbal topological map M_t = G_t ⊕ D ⊕ T ⊕ P ⊕ A: the short-term memory of one episode."""

from __future__ import annotations

import re
from collections.abc import Collection, Iterable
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


# A caption's stock opening ("The scene depicts ..."), which says nothing about the place.
_STOCK_OPENING = re.compile(
    r"^(?:in )?(?:the|this) (?:scene|image|picture|photo|view)(?: from [a-z ]+?)?"
    r" (?:depicts|features|shows|consists of|includes|contains|displays|captures|presents|is of)\s+",
    re.I,
)
# Words a clipped label should not end on ("wall with a picture of the" -> "wall with a picture").
_DANGLING = frozenset(
    [
        "a",
        "an",
        "the",
        "of",
        "with",
        "and",
        "or",
        "to",
        "in",
        "on",
        "at",
        "by",
        "for",
        "from",
        "into",
        "onto",
        "is",
        "are",
        "its",
        "their",
        "that",
        "which",
        "while",
        "as",
    ]
)
_ARTICLE = re.compile(r"^(?:a|an|the) ", re.I)
_CLAUSE = re.compile(r"(?<=[,;.])\s+")
# The words app.core.geometry.direction_word gives (the start of a description's view lines).
DIRECTIONS = frozenset(
    ("front", "front-right", "right", "back-right", "behind", "back-left", "left", "front-left")
)


def view_label(text: str, limit: int) -> str:
    """A caption's short label: its stock opening and article dropped, then its whole clauses while they fit in
    ``limit`` characters, else the first one cut at a word ("The scene depicts a lobby with couches, a table and
    a lamp." -> "lobby with couches, a table and a lamp" or, shorter, "lobby with couches"). No ellipsis: a label
    is a label, and the mark would cost a token on most lines."""
    text = _ARTICLE.sub("", _STOCK_OPENING.sub("", " ".join(text.split()))).rstrip(" .")
    taken = ""
    for clause in _CLAUSE.split(text):
        joined = f"{taken} {clause}" if taken else clause
        if len(joined.rstrip(",;:.")) > limit:
            break
        taken = joined
    if taken:
        return taken.rstrip(",;:. ")
    words = text[:limit].split(" ")[:-1] or [text[: limit - 1]]  # whole words only, the last one cut off
    while len(words) > 1 and words[-1].lower().strip(",;:.") in _DANGLING:
        words.pop()
    return " ".join(words).rstrip(" ,;:.")


def _view_line(line: str) -> tuple[str, str] | None:
    """("front-left", caption) for a "front-left: caption" line of a description, else None."""
    direction, sep, caption = line.partition(": ")
    word = direction.strip()
    if not sep or not caption.strip() or word.split(",")[0] not in DIRECTIONS:
        return None
    return word, caption.strip()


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
        if not here["visited"]:
            # What was seen on arriving, kept as it was: the trajectory entry of this visit is rendered from it,
            # so the entry stays the same text in every later prompt (a later visit from another heading
            # rewrites "description", not this).
            here["arrival"] = {
                "description": description,
                "exits": [
                    [
                        line.viewpoint_id,
                        line.direction + (f", {line.vertical}" if line.vertical else ""),
                        line.text,
                    ]
                    for line in candidate_lines(observation)
                ],
            }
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

    def views_in_entry(self, node: str) -> bool:
        """Whether the current step's trajectory entry writes out what is seen at ``node`` (its views and exits):
        on its first visit, when what was seen on arriving is kept."""
        return (
            node in self.graph
            and bool(self.graph.nodes[node].get("arrival"))
            and all(d.viewpoint_id != node for d in self.decisions)
        )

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
    def encode_trajectory(
        self,
        *,
        description_chars: int = 120,
        view_chars: int = 26,
        exit_chars: int = 42,
        pending: str | None = None,
    ) -> str:
        """One entry per decided step, oldest first: the place, what was seen there on its first visit (the
        description's first line, clipped to ``description_chars``, then one line per view: its direction, a
        label of at most ``exit_chars`` characters with the places reachable that way, or ``view_chars`` for a
        view no exit lies in) and the move taken. An
        entry depends only on what was known when its step was decided (place numbers, what was seen on
        arriving, the recorded action), so the text only ever grows: consecutive prompts share it as a prefix.
        With ``pending``, the current (undecided) step gets its entry too, ending in "then: <pending>": the next
        step's prompt repeats that entry up to "then:"."""
        name = {n: f"Place {d['number']}" for n, d in self.graph.nodes(data=True)}
        entries: list[str] = []
        first_step: dict[str, int] = {}

        def head(step_index: int, node: str) -> str:
            text = f"Step {step_index + 1} at {name[node]}"
            if node in first_step:
                return text + f" (visited before, at step {first_step[node] + 1})"
            first_step[node] = step_index
            return text + self._seen(node, description_chars, view_chars, exit_chars)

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

    def _seen(self, node: str, description_chars: int, view_chars: int, exit_chars: int) -> str:
        """ ": <description head>" and the entry's view lines, from what was seen on the node's first visit."""
        attrs = self.graph.nodes[node]
        arrival = attrs.get("arrival")
        if not arrival:  # a map stored before arrivals were kept: the description and the exits
            desc = attrs["description"] or "no description"
            text = f": {description_head(desc, description_chars)[0]}"
            exits = sorted(self.number(n) for n in self.graph.neighbors(node))
            return text + (f"\n  exits: {_places(exits)}" if exits else "")
        lines = [ln.strip() for ln in (arrival["description"] or "").split("\n") if ln.strip()]
        text = ""
        if lines and _view_line(lines[0]) is None:
            text = f": {_clip(lines.pop(0), description_chars)}"
        unplaced = [(vp, direction, caption or "") for vp, direction, caption in arrival["exits"]]
        body: list[str] = []
        for line in lines:
            view = _view_line(line)
            if view is None:  # "nearby objects: ...", or any other line of the description
                body.append(view_label(line, exit_chars + 40))
                continue
            direction, caption = view
            key = caption.rstrip(" .")
            # an exit whose text repeats this view's caption lies in it (the R2R world writes them so)
            here = [e for e in unplaced if key and e[2].startswith(key)]
            unplaced = [e for e in unplaced if e not in here]
            limit = exit_chars if here else view_chars
            body.append(f"{direction}: {view_label(caption, limit)}" + self._to(e[0] for e in here))
        for vp, direction, caption in unplaced:
            seen = f"{direction}: {view_label(caption, exit_chars)}" if caption else direction
            body.append(seen + self._to([vp]))
        if not text and not body:
            text = ": no description"
        return text + "".join(f"\n  {line}" for line in body)

    def _to(self, nodes: Iterable[str]) -> str:
        numbers = sorted(self.number(n) for n in nodes if n in self.graph)
        return f" (to {_places(numbers)})" if numbers else ""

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
