"""A procedural text world with no external data: small two-floor houses with rooms, objects and R2R-style routes.

Each house is a grid of 5 m rooms (2x2 viewpoints each, jittered) on the ground floor, a stairwell whose stairs
climb to a landing on the upper floor (1.5 m up per stair viewpoint, so the moves are visibly sloped), and a few
upper rooms. Objects stand next to viewpoints. Instructions are templated from the ground-truth shortest path with
turn words computed from the geometry ("Walk past the sofa and turn left into the kitchen. Stop next to the
fridge."). Everything is drawn from one seeded RNG, so a seed always gives the same world.
"""

from __future__ import annotations

import hashlib
import math
import random
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import networkx as nx

from app.core.geometry import TWO_PI, elevation_to, heading_to, wrap_angle
from app.core.navgraph import NavigationGraph, Position
from app.core.observation import Candidate, Observation, SeenObject, View
from app.sim.world import Episode

CELL = 5.0
SLOT_OFFSETS = (1.25, 3.75)
FLOOR_HEIGHT = 3.0
CAMERA_HEIGHT = 1.5
JITTER = 0.3
STAIRWELL, LANDING = "stairwell", "landing"
SECTORS = 8
SLOPE = 0.2  # radians of elevation above which a move counts as stairs

GROUND_ROOMS: dict[str, tuple[str, ...]] = {
    "kitchen": ("fridge", "stove", "kitchen island", "microwave"),
    "living room": ("sofa", "coffee table", "television", "fireplace"),
    "dining room": ("dining table", "chandelier", "china cabinet", "sideboard"),
    "bathroom": ("bathtub", "toilet", "bathroom sink", "towel rack"),
    "office": ("desk", "bookshelf", "office chair", "filing cabinet"),
    "laundry room": ("washing machine", "dryer", "ironing board", "laundry basket"),
    "family room": ("piano", "sectional couch", "floor lamp", "bean bag"),
    "entryway": ("front door", "coat rack", "shoe bench", "umbrella stand"),
    "hallway": ("framed painting", "console table", "potted plant", "runner rug"),
}
UPPER_ROOMS: dict[str, tuple[str, ...]] = {
    "bedroom": ("bed", "nightstand", "wardrobe", "dresser"),
    "master bedroom": ("king bed", "vanity table", "armchair", "cedar chest"),
    "kids room": ("bunk bed", "toy chest", "rocking horse"),
    "study": ("writing desk", "globe", "reading lamp"),
    "upstairs bathroom": ("shower", "double sink", "laundry hamper"),
    "guest room": ("guest bed", "luggage rack", "full-length mirror"),
}
STAIR_OBJECTS: dict[str, tuple[str, ...]] = {
    STAIRWELL: ("banister", "grandfather clock"),
    LANDING: ("railing", "skylight", "window seat"),
}
SPLIT_PATHS = {"test": (0, 8), "train": (8, 24)}  # per house: slice of its shuffled route pool
MIN_HOPS, MAX_HOPS = 2, 9


class Phrasing(NamedTuple):
    """One way of saying a route; `{o}` object, `{r}` room, `{w}` turn word, `{d}` up/down."""

    pass_by: str
    through: str
    joiner: str
    enter: str
    stairs: str
    stop: str


PHRASINGS = (
    Phrasing(
        "walk past the {o}",
        "walk through the {r}",
        " and ",
        "{w} into the {r}",
        "go {d} the stairs",
        "Stop next to the {o}.",
    ),
    Phrasing(
        "go past the {o}",
        "go through the {r}",
        ", then ",
        "{w} and enter the {r}",
        "take the stairs {d}",
        "Wait by the {o}.",
    ),
    Phrasing(
        "pass the {o}",
        "cross the {r}",
        ". Then ",
        "{w} to reach the {r}",
        "climb {d} the stairs",
        "Stop at the {o}.",
    ),
)


@dataclass(frozen=True)
class _Object:
    name: str
    room: str
    anchor: str
    position: Position


@dataclass
class _Room:
    name: str
    floor: int
    cell: tuple[int, int]
    slots: dict[tuple[int, int], str] = field(default_factory=dict)
    viewpoints: list[str] = field(default_factory=list)
    objects: list[_Object] = field(default_factory=list)


@dataclass
class _House:
    scan: str
    index: int
    graph: NavigationGraph
    positions: dict[str, Position]
    rooms: list[_Room]
    room_of: dict[str, _Room]
    anchored: dict[str, _Object]
    observations: dict[str, Observation] = field(default_factory=dict)


def turn_word(relative: float) -> str:
    """Egocentric turn for a change of direction (radians, positive = right): the words instructions use."""
    deg = math.degrees(wrap_angle(relative))
    if abs(deg) <= 45.0:
        return "go straight"
    if abs(deg) >= 135.0:
        return "turn around"
    return "turn right" if deg > 0 else "turn left"


def _article(name: str) -> str:
    return f"an {name}" if name[0] in "aeiou" else f"a {name}"


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


class _HouseBuilder:
    """Lays out one house from its own RNG."""

    def __init__(self, seed: int, index: int) -> None:
        self.rng = random.Random(f"sevln-synthetic-{seed}-{index}")
        self.seed = seed
        self.index = index
        self.scan = f"synth-{index:03d}"
        self.positions: dict[str, Position] = {}
        self.edges: list[tuple[str, str]] = []
        self.rooms: list[_Room] = []

    def _vp_id(self, *key: object) -> str:
        return hashlib.md5(f"{self.seed}/{self.scan}/{key}".encode(), usedforsecurity=False).hexdigest()

    def _slot(self, room: _Room, ix: int, iy: int, jitter: bool = True) -> str:
        vp = self._vp_id(room.floor, room.cell, ix, iy)
        dx = self.rng.uniform(-JITTER, JITTER) if jitter else 0.0
        dy = self.rng.uniform(-JITTER, JITTER) if jitter else 0.0
        x = room.cell[0] * CELL + SLOT_OFFSETS[ix] + dx
        y = room.cell[1] * CELL + SLOT_OFFSETS[iy] + dy
        self.positions[vp] = (round(x, 3), round(y, 3), room.floor * FLOOR_HEIGHT + CAMERA_HEIGHT)
        room.slots[(ix, iy)] = vp
        room.viewpoints.append(vp)
        return vp

    def _regular_room(self, name: str, floor: int, cell: tuple[int, int]) -> _Room:
        room = _Room(name, floor, cell)
        s = {(ix, iy): self._slot(room, ix, iy) for ix in (0, 1) for iy in (0, 1)}
        self.edges += [(s[0, 0], s[1, 0]), (s[0, 1], s[1, 1]), (s[0, 0], s[0, 1]), (s[1, 0], s[1, 1])]
        if self.rng.random() < 0.5:
            self.edges.append((s[0, 0], s[1, 1]))
        self.rooms.append(room)
        return room

    def _stairs(self, cell: tuple[int, int]) -> tuple[_Room, _Room]:
        """Stairwell (two ground viewpoints + one mid-flight) and the landing above it."""
        well = _Room(STAIRWELL, 0, cell)
        a, b = self._slot(well, 0, 0, jitter=False), self._slot(well, 1, 0, jitter=False)
        mid = self._vp_id(0, cell, "stairs")
        self.positions[mid] = (
            cell[0] * CELL + SLOT_OFFSETS[1],
            cell[1] * CELL + SLOT_OFFSETS[1],
            CAMERA_HEIGHT + FLOOR_HEIGHT / 2,
        )
        well.viewpoints.append(mid)
        landing = _Room(LANDING, 1, cell)
        top = self._slot(landing, 0, 1, jitter=False)
        c, d = self._slot(landing, 0, 0, jitter=False), self._slot(landing, 1, 0, jitter=False)
        self.edges += [(a, b), (b, mid), (mid, top), (top, c), (c, d)]
        self.rooms += [well, landing]
        return well, landing

    @staticmethod
    def _door_pairs(r1: _Room, r2: _Room) -> list[tuple[str, str]]:
        """Viewpoint pairs facing each other across the wall two side-by-side rooms share."""
        lo, hi = (r1, r2) if r1.cell <= r2.cell else (r2, r1)
        dx, dy = hi.cell[0] - lo.cell[0], hi.cell[1] - lo.cell[1]
        pairs: list[tuple[str, str]] = []
        for k in (0, 1):
            a, b = ((1, k), (0, k)) if (dx, dy) == (1, 0) else ((k, 1), (k, 0))
            if a in lo.slots and b in hi.slots:
                pairs.append((lo.slots[a], hi.slots[b]))
        return pairs

    def _connect(self, rooms: dict[tuple[int, int], _Room], extra_doors: int) -> None:
        """Random spanning tree of doors over adjacent rooms (Prim), plus a few extra doors for loops."""
        adjacent = [
            (c, (c[0] + dx, c[1] + dy))
            for c in sorted(rooms)
            for dx, dy in ((1, 0), (0, 1))
            if (c[0] + dx, c[1] + dy) in rooms and self._door_pairs(rooms[c], rooms[(c[0] + dx, c[1] + dy)])
        ]
        start = self.rng.choice(sorted(rooms))
        joined, used = {start}, set()
        while len(joined) < len(rooms):
            frontier = [e for e in adjacent if (e[0] in joined) != (e[1] in joined)]
            if not frontier:
                raise RuntimeError(f"{self.scan}: room layout is not connected")  # cannot happen by design
            edge = self.rng.choice(frontier)
            used.add(edge)
            joined.update(edge)
        spare = [e for e in adjacent if e not in used]
        used.update(self.rng.sample(spare, min(extra_doors, len(spare))))
        for c1, c2 in sorted(used):
            self.edges.append(self.rng.choice(self._door_pairs(rooms[c1], rooms[c2])))

    def _place_objects(self, room: _Room, names: tuple[str, ...], count: int) -> None:
        anchors = self.rng.sample(sorted(room.slots.values()), min(count, len(room.slots)))
        for name, anchor in zip(self.rng.sample(names, len(anchors)), anchors, strict=True):
            angle = self.rng.uniform(0.0, TWO_PI)
            x, y, z = self.positions[anchor]
            pos = (round(x + math.sin(angle), 3), round(y + math.cos(angle), 3), z - 0.7)
            room.objects.append(_Object(name, room.name, anchor, pos))

    def _growth_cells(
        self, placed: dict[tuple[int, int], _Room], cols: int, rows: int
    ) -> list[tuple[int, int]]:
        """Free in-grid cells next to a placed room that a door could join (probed with a full 2x2 room)."""
        options: list[tuple[int, int]] = []
        for x in range(cols):
            for y in range(rows):
                if (x, y) in placed:
                    continue
                probe = _probe_room((x, y))
                near = [placed[n] for n in ((x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)) if n in placed]
                if any(self._door_pairs(room, probe) for room in near):
                    options.append((x, y))
        if not options:
            raise RuntimeError(f"{self.scan}: no room left to grow the upper floor into")
        return options

    def build(self) -> _House:
        rng = self.rng
        cols, rows = 3, rng.choice((2, 3))
        cells = [(x, y) for y in range(rows) for x in range(cols)]
        stair_cell = rng.choice(cells)
        ground: dict[tuple[int, int], _Room] = {}
        names = rng.sample(sorted(GROUND_ROOMS), len(cells) - 1)
        for cell in cells:
            if cell != stair_cell:
                ground[cell] = self._regular_room(names.pop(), 0, cell)
        well, landing = self._stairs(stair_cell)
        ground[stair_cell] = well
        upper: dict[tuple[int, int], _Room] = {stair_cell: landing}
        upper_names = rng.sample(sorted(UPPER_ROOMS), rng.randint(2, 3))
        for name in upper_names:
            cell = rng.choice(self._growth_cells(upper, cols, rows))
            upper[cell] = self._regular_room(name, 1, cell)
        self._connect(ground, extra_doors=rng.randint(0, 2))
        self._connect(upper, extra_doors=0)
        for room in self.rooms:
            if room.name in STAIR_OBJECTS:
                self._place_objects(room, STAIR_OBJECTS[room.name], rng.randint(1, 2))
            else:
                table = GROUND_ROOMS if room.floor == 0 else UPPER_ROOMS
                self._place_objects(room, table[room.name], rng.randint(2, 3))
        room_of = {vp: room for room in self.rooms for vp in room.viewpoints}
        anchored = {o.anchor: o for room in self.rooms for o in room.objects}
        graph = NavigationGraph(self.positions, self.edges)
        return _House(self.scan, self.index, graph, dict(self.positions), self.rooms, room_of, anchored)


def _probe_room(cell: tuple[int, int]) -> _Room:
    """A stand-in regular room (all four slots) used to ask whether a door to `cell` could exist."""
    room = _Room("probe", 1, cell)
    room.slots = {(ix, iy): f"probe-{ix}{iy}" for ix in (0, 1) for iy in (0, 1)}
    return room


class SyntheticWorld:
    """A NavigationWorld of procedural houses "synth-000", "synth-001", ... with splits synthetic:test/train."""

    def __init__(self, seed: int = 0, houses: int = 6) -> None:
        if houses < 1:
            raise ValueError(f"houses must be at least 1, got {houses}")
        self.seed = seed
        self._houses = {h.scan: h for h in (_HouseBuilder(seed, i).build() for i in range(houses))}
        self._pools: dict[str, list[list[str]]] = {}
        self._episodes: dict[str, list[Episode]] = {}

    # -- structure -------------------------------------------------------------------------------------------

    def scans(self) -> list[str]:
        """House ids in order."""
        return list(self._houses)

    def _house(self, scan: str) -> _House:
        house = self._houses.get(scan)
        if house is None:
            raise ValueError(f"unknown scan {scan!r}; this world has {', '.join(self._houses)}")
        return house

    def graph(self, scan: str) -> NavigationGraph:
        """The house's navigation graph."""
        return self._house(scan).graph

    def environment_wire(self, scan: str) -> dict[str, Any]:
        """The PUT /v1/environments body for this house."""
        return self.graph(scan).to_wire()

    def room_of(self, scan: str, viewpoint_id: str) -> str:
        """Name of the room a viewpoint is in (ground truth, for tests and reports)."""
        house = self._house(scan)
        if viewpoint_id not in house.room_of:
            raise ValueError(f"viewpoint {viewpoint_id!r} is not in {scan!r}")
        return house.room_of[viewpoint_id].name

    def landmark_at(self, scan: str, viewpoint_id: str) -> str | None:
        """The object standing next to a viewpoint, if any."""
        obj = self._house(scan).anchored.get(viewpoint_id)
        return obj.name if obj else None

    def heading_after_move(self, scan: str, src: str, dst: str) -> float:
        """Direction of the move src -> dst (they must be neighbours)."""
        house = self._house(scan)
        if src not in house.graph or dst not in house.graph.neighbours(src):
            raise ValueError(f"viewpoint {dst!r} is not a navigable neighbour of {src!r} in {scan!r}")
        return heading_to(house.positions[src], house.positions[dst])

    # -- observations ----------------------------------------------------------------------------------------

    def observe(self, scan: str, viewpoint_id: str, heading: float) -> Observation:
        """What the robot sees at a viewpoint: sector captions, nearby objects, candidates with captions."""
        if not math.isfinite(heading):
            raise ValueError(f"heading must be a finite number of radians, got {heading}")
        house = self._house(scan)
        base = house.observations.get(viewpoint_id)
        if base is None:
            if viewpoint_id not in house.positions:
                raise ValueError(f"viewpoint {viewpoint_id!r} is not in {scan!r}")
            base = self._build_observation(house, viewpoint_id)
            house.observations[viewpoint_id] = base
        return base.model_copy(
            update={
                "heading": float(heading),
                "views": list(base.views),
                "objects": list(base.objects),
                "candidates": list(base.candidates),
            }
        )

    def _candidate_text(self, house: _House, src: str, dst: str) -> str:
        """What one sees looking from src towards dst: the room there and what stands in it."""
        here, there = house.room_of[src], house.room_of[dst]
        slope = elevation_to(house.positions[src], house.positions[dst])
        if slope > SLOPE:
            return "stairs going up" + (f" to the {there.name}" if there.name == LANDING else "")
        if slope < -SLOPE:
            return "stairs going down" + (f" to the {there.name}" if there.name == STAIRWELL else "")
        near = sorted(there.objects, key=lambda o: math.dist(o.position, house.positions[dst]))
        things = [_article(o.name) for o in near[:2]]
        if there is here:
            anchored = house.anchored.get(dst)
            return f"the {here.name}" + (f" near the {anchored.name}" if anchored else "")
        return f"a doorway into the {there.name}" + (f" with {_join(things)}" if things else "")

    def _build_observation(self, house: _House, vp: str) -> Observation:
        room = house.room_of[vp]
        pos = house.positions[vp]
        seen = sorted(
            (
                SeenObject(
                    name=o.name, heading=heading_to(pos, o.position), distance=math.dist(pos, o.position)
                )
                for o in room.objects
            ),
            key=lambda o: (o.distance, o.name),
        )
        candidates = [
            Candidate(
                viewpoint_id=nb,
                heading=heading_to(pos, house.positions[nb]),
                elevation=elevation_to(pos, house.positions[nb]),
                distance=math.dist(pos, house.positions[nb]),
                text=self._candidate_text(house, vp, nb),
                position=house.positions[nb],
            )
            for nb in sorted(house.graph.neighbours(vp))
        ]
        # Doorways and stairs show in the sector captions; viewpoints inside the same room do not.
        exits = [
            c for c in candidates if house.room_of[c.viewpoint_id] is not room or abs(c.elevation) > SLOPE
        ]
        views: list[View] = []
        for i in range(SECTORS):
            lo, hi = i * TWO_PI / SECTORS, (i + 1) * TWO_PI / SECTORS
            things = [_article(o.name) for o in seen if lo <= (o.heading or 0.0) < hi]
            things += [c.text for c in exits if lo <= c.heading < hi and c.text]
            text = f"the {room.name} with {_join(things)}" if things else f"a plain wall of the {room.name}"
            views.append(View(heading=(i + 0.5) * TWO_PI / SECTORS, elevation=0.0, text=text))
        doors = sum(
            1 for c in exits if house.room_of[c.viewpoint_id] is not room and abs(c.elevation) <= SLOPE
        )
        parts = [_article(o.name) for o in seen]
        if doors:
            parts.append("a doorway" if doors == 1 else f"{doors} doorways")
        if any(abs(c.elevation) > SLOPE for c in exits):
            parts.append("stairs")
        description = f"{_article(room.name)} with {_join(parts)}" if parts else _article(room.name)
        return Observation(
            viewpoint_id=vp,
            heading=0.0,
            elevation=0.0,
            position=pos,
            description=description,
            views=views,
            objects=seen,
            candidates=candidates,
        )

    # -- episodes --------------------------------------------------------------------------------------------

    def _route_pool(self, house: _House) -> list[list[str]]:
        """All start-goal routes worth an instruction, shuffled deterministically.

        A route starts and ends in different rooms, ends next to an object (so "stop next to the X" is true),
        never ends on the stairs, and takes MIN_HOPS..MAX_HOPS moves along the shortest path.
        """
        cached = self._pools.get(house.scan)
        if cached is not None:
            return cached
        goals = sorted(vp for vp in house.anchored if house.room_of[vp].name not in (STAIRWELL, LANDING))
        routes: list[list[str]] = []
        for start in sorted(house.positions):
            if start not in house.room_of[start].slots.values():
                continue  # never start mid-flight on the stairs
            paths = nx.single_source_dijkstra_path(house.graph.graph, start, weight="weight")
            for goal in goals:
                path = paths.get(goal)
                if (
                    path
                    and house.room_of[goal] is not house.room_of[start]
                    and MIN_HOPS <= len(path) - 1 <= MAX_HOPS
                ):
                    routes.append(path)
        random.Random(f"sevln-routes-{self.seed}-{house.index}").shuffle(routes)
        self._pools[house.scan] = routes
        return routes

    @staticmethod
    def _next_landmark(house: _House, path: list[str]) -> str | None:
        """The first object beside the path before it leaves the start room (the goal's object excluded)."""
        room = house.room_of[path[0]]
        for vp in path[1:-1]:
            if house.room_of[vp] is not room:
                return None
            if vp in house.anchored:
                return house.anchored[vp].name
        return None

    def _instructions(self, house: _House, path: list[str], start_heading: float) -> list[str]:
        """Three phrasings of one route; turn words follow from the geometry of each move."""
        pos, room_of = house.positions, house.room_of
        out: list[str] = []
        for ph in PHRASINGS:
            clauses: list[str] = []
            prev = start_heading
            passed: set[str] = set()
            first_is_turn = False
            for t, (a, b) in enumerate(zip(path, path[1:], strict=False)):
                h = heading_to(pos[a], pos[b])
                slope = elevation_to(pos[a], pos[b])
                here, there = room_of[a], room_of[b]
                if abs(slope) > SLOPE:
                    flight = t > 0 and abs(elevation_to(pos[path[t - 1]], pos[a])) > SLOPE
                    if not flight:
                        clauses.append(ph.stairs.format(d="up" if slope > 0 else "down"))
                elif there is not here:
                    clauses.append(ph.enter.format(w=turn_word(h - prev), r=there.name))
                    first_is_turn = first_is_turn or t == 0
                else:
                    obj = house.anchored.get(b)
                    if obj and b != path[-1] and here.name not in passed:
                        clauses.append(ph.pass_by.format(o=obj.name))
                        passed.add(here.name)
                    elif t == 0:
                        ahead = self._next_landmark(house, path)
                        if ahead:
                            clauses.append(ph.pass_by.format(o=ahead))
                            passed.add(here.name)
                        else:
                            clauses.append(ph.through.format(r=here.name))
                prev = h
            if not first_is_turn:
                first = turn_word(heading_to(pos[path[0]], pos[path[1]]) - start_heading)
                clauses[0] = f"{first} and {clauses[0]}"
            text = ph.joiner.join(clauses)
            goal_obj = house.anchored[path[-1]]
            out.append(f"{text[0].upper()}{text[1:]}. {ph.stop.format(o=goal_obj.name)}")
        return out

    def episodes(self, split: str, limit: int | None = None) -> list[Episode]:
        """synthetic:test (8 routes per house) or synthetic:train (16), three instructions per route.

        Routes are interleaved across houses (route 0 of every house, then route 1, ...) so a small `limit`
        still visits every house; ids are "<path_id>_<k>" with path_id = house * 100 + route.
        """
        if limit is not None and limit < 0:
            raise ValueError(f"limit must be None or a non-negative count, got {limit}")
        kind, _, name = split.partition(":")
        if kind != "synthetic" or name not in SPLIT_PATHS:
            raise ValueError(f"unknown split {split!r}; known splits: synthetic:test, synthetic:train")
        cached = self._episodes.get(split)
        if cached is None:
            cached = self._make_episodes(split, *SPLIT_PATHS[name])
            self._episodes[split] = cached
        return list(cached if limit is None else cached[:limit])

    def _make_episodes(self, split: str, first: int, stop: int) -> list[Episode]:
        episodes: list[Episode] = []
        for n in range(first, stop):
            for house in self._houses.values():
                pool = self._route_pool(house)
                if n >= len(pool):
                    continue
                path = pool[n]
                rng = random.Random(f"sevln-heading-{self.seed}-{house.index}-{n}")
                heading = round(rng.uniform(0.0, TWO_PI), 3)
                path_id = house.index * 100 + n
                for k, text in enumerate(self._instructions(house, path, heading)):
                    episodes.append(
                        Episode(
                            id=f"{path_id}_{k}",
                            dataset=split,
                            scan=house.scan,
                            instruction=text,
                            path=list(path),
                            heading=heading,
                            distance=round(house.graph.distance(path[0], path[-1]), 2),
                            target_viewpoints=frozenset(),
                            path_id=path_id,
                        )
                    )
        return episodes
