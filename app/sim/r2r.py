"""R2R / REVERIE as a text world: Matterport3D graphs plus NavGPT's captions, read from the data folder
(app.sim.data: --data-dir, else SEVLN_DATA_DIR, else ./data; app.sim.data.check_data_dir validates it).

Layout (docs/data.md): `connectivity/<scan>_connectivity.json`, `navgpt_observations/*`, `r2r/*.json`,
`reverie/*.json`, `reverie/BBoxes.json`. Everything is loaded lazily per scan and cached, and each viewpoint's
observation is built once; `observe()` then only copies it with the requested heading.

What the robot is told is what it could see from where it stands: candidate texts are captions of the *current*
viewpoint's sector facing the candidate, never the candidate viewpoint's own captions.
"""

from __future__ import annotations

import json
import math
import re
import threading
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from app.core.geometry import TWO_PI, wrap_angle
from app.core.navgraph import NavigationGraph, Position
from app.core.observation import Candidate, Observation, SeenObject, View
from app.sim.world import Episode

_T = TypeVar("_T")


SECTORS = 8
SECTOR_DEG = 360.0 / SECTORS
CANDIDATE_OBJECT_WINDOW = math.radians(30.0)
MAX_CANDIDATE_OBJECTS = 4

R2R_SPLITS = ("train", "val_seen", "val_unseen", "test")
REVERIE_SPLITS = ("val_seen", "val_unseen")
SPLITS = (*(f"r2r:{s}" for s in R2R_SPLITS), "mapgpt72", *(f"reverie:{s}" for s in REVERIE_SPLITS))

_INSTANCE_SUFFIX = re.compile(r"\s*_\d+$")
_SPACES = re.compile(r"\s+")


def clean_object_name(raw: str) -> str:
    """'chair_2' -> 'chair', 'sofa chair ' -> 'sofa chair': the suffixes number objects within one sector only."""
    return _SPACES.sub(" ", _INSTANCE_SUFFIX.sub("", raw.strip())).strip() or raw.strip() or "object"


def sector_of(heading: float) -> int:
    """Index of the 45-degree caption sector holding an absolute heading (sector i = i*45 .. (i+1)*45 deg)."""
    return int(math.degrees(heading % TWO_PI) // SECTOR_DEG) % SECTORS


@dataclass
class _ObjectEntry:
    name: str
    heading: float  # radians, absolute, in [0, 2pi)
    distance: float


@dataclass
class _Perception:
    """One scan's NavGPT text perception, plus the observations built from it so far."""

    captions: dict[str, list[str]]
    descriptions: dict[str, str]
    objects: dict[str, list[_ObjectEntry]]
    navigable: dict[str, dict[str, dict[str, float]]]
    observations: dict[str, Observation] = field(default_factory=dict)


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(
            f"missing data file {path}; is SEVLN_DATA_DIR pointing at the complete data folder?"
        )
    with path.open(encoding="utf-8") as fh:
        return json.load(fh)


class R2RTextWorld:
    """A NavigationWorld over the R2R / MapGPT-72 / REVERIE splits with NavGPT text observations."""

    def __init__(self, data_dir: Path) -> None:
        data_dir = Path(data_dir)
        if not data_dir.is_dir():
            raise FileNotFoundError(
                f"VLN data directory {data_dir} does not exist: pass --data-dir or set SEVLN_DATA_DIR to the "
                "folder holding connectivity/, navgpt_observations/, r2r/ and reverie/"
            )
        for sub in ("connectivity", "navgpt_observations"):
            if not (data_dir / sub).is_dir():
                raise FileNotFoundError(
                    f"VLN data directory {data_dir} has no {sub}/ folder: SEVLN_DATA_DIR must point at the "
                    "folder holding connectivity/, navgpt_observations/, r2r/ and reverie/"
                )
        self.data_dir = data_dir
        self._lock = threading.RLock()
        self._graphs: dict[str, NavigationGraph] = {}
        self._perceptions: dict[str, _Perception] = {}
        self._scan_ids: tuple[str, ...] | None = None
        self._episodes: dict[str, list[Episode]] = {}
        self._targets: dict[tuple[str, str], frozenset[str]] | None = None

    # -- scans -----------------------------------------------------------------------------------------------

    def scans(self) -> tuple[str, ...]:
        """All scan ids with a navigation graph (connectivity/scans.txt)."""
        if self._scan_ids is None:
            path = self.data_dir / "connectivity" / "scans.txt"
            if path.is_file():
                ids = [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
            else:
                ids = sorted(
                    p.name.removesuffix("_connectivity.json")
                    for p in (self.data_dir / "connectivity").glob("*_connectivity.json")
                )
            self._scan_ids = tuple(ids)
        return self._scan_ids

    def _check_scan(self, scan: str) -> None:
        if scan not in self.scans():
            raise ValueError(f"unknown scan {scan!r}: it is not listed in {self.data_dir / 'connectivity'}")

    def graph(self, scan: str) -> NavigationGraph:
        """Included viewpoints and unobstructed edges between them; positions from pose[3], pose[7], pose[11]."""
        return self._cached(self._graphs, scan, self._load_graph)

    def _cached(self, store: dict[str, _T], scan: str, load: Callable[[str], _T]) -> _T:
        """Load a scan's data once, even when several threads ask for it at the same time."""
        cached = store.get(scan)
        if cached is None:
            with self._lock:
                cached = store.get(scan)
                if cached is None:
                    cached = load(scan)
                    store[scan] = cached
        return cached

    def _load_graph(self, scan: str) -> NavigationGraph:
        self._check_scan(scan)
        entries = _read_json(self.data_dir / "connectivity" / f"{scan}_connectivity.json")
        included = [bool(e["included"]) for e in entries]
        positions: dict[str, Position] = {}
        edges: set[tuple[str, str]] = set()
        for i, entry in enumerate(entries):
            if not included[i]:
                continue
            pose = entry["pose"]
            a = entry["image_id"]
            positions[a] = (float(pose[3]), float(pose[7]), float(pose[11]))
            for j, open_ in enumerate(entry["unobstructed"]):
                if open_ and included[j] and i != j:
                    b = entries[j]["image_id"]
                    edges.add((a, b) if a < b else (b, a))
        return NavigationGraph(positions, sorted(edges))

    def _perception(self, scan: str) -> _Perception:
        return self._cached(self._perceptions, scan, self._load_perception)

    def _load_perception(self, scan: str) -> _Perception:
        self._check_scan(scan)
        obs_dir = self.data_dir / "navgpt_observations"
        raw_objects = _read_json(obs_dir / "objects_list" / f"{scan}.json")
        objects = {
            vp: [
                _ObjectEntry(
                    clean_object_name(name), math.radians(float(o["heading"])) % TWO_PI, float(o["distance"])
                )
                for sector in sectors
                for name, o in sector.items()
            ]
            for vp, sectors in raw_objects.items()
        }
        return _Perception(
            captions=_read_json(obs_dir / "observations_list_summarized" / f"{scan}.json"),
            descriptions=_read_json(obs_dir / "observations_summarized" / f"{scan}_summarized.json"),
            objects=objects,
            navigable=_read_json(obs_dir / "navigable" / f"{scan}_navigable.json"),
        )

    def environment_wire(self, scan: str) -> dict[str, Any]:
        """The PUT /v1/environments body for this scan."""
        return self.graph(scan).to_wire()

    def heading_after_move(self, scan: str, src: str, dst: str) -> float:
        """The navigable heading from src to dst (the agent faces the way it moved)."""
        neighbours = self._perception(scan).navigable.get(src)
        if neighbours is None:
            raise ValueError(f"viewpoint {src!r} is not in scan {scan!r}")
        if dst not in neighbours:
            raise ValueError(f"viewpoint {dst!r} is not a navigable neighbour of {src!r} in scan {scan!r}")
        return float(neighbours[dst]["heading"])

    # -- observations ----------------------------------------------------------------------------------------

    def observe(self, scan: str, viewpoint_id: str, heading: float) -> Observation:
        """The cached observation of the viewpoint, facing `heading` (absolute, radians)."""
        if not math.isfinite(heading):
            raise ValueError(f"heading must be a finite number of radians, got {heading}")
        data = self._perception(scan)
        base = data.observations.get(viewpoint_id)
        if base is None:
            base = self._build_observation(data, self.graph(scan), scan, viewpoint_id)
            data.observations[viewpoint_id] = base
        # Fresh lists so a caller mutating them cannot corrupt the cache; the items themselves are frozen.
        return base.model_copy(
            update={
                "heading": float(heading),
                "views": list(base.views),
                "objects": list(base.objects),
                "candidates": list(base.candidates),
            }
        )

    def _build_observation(
        self, data: _Perception, graph: NavigationGraph, scan: str, vp: str
    ) -> Observation:
        if vp not in graph:
            raise ValueError(f"viewpoint {vp!r} is not an included viewpoint of scan {scan!r}")
        captions = data.captions.get(vp) or [""] * SECTORS
        entries = data.objects.get(vp, [])
        views = [
            View(
                heading=math.radians(i * SECTOR_DEG + SECTOR_DEG / 2), elevation=0.0, text=captions[i] or None
            )
            for i in range(SECTORS)
        ]
        candidates = [
            Candidate(
                viewpoint_id=nb,
                heading=float(nav["heading"]),
                elevation=float(nav["elevation"]),
                distance=float(nav["distance"]),
                position=graph.position(nb) if nb in graph else None,
                text=self._candidate_text(captions, entries, float(nav["heading"])),
            )
            for nb, nav in sorted(data.navigable.get(vp, {}).items())
        ]
        return Observation(
            viewpoint_id=vp,
            heading=0.0,
            elevation=0.0,
            position=graph.position(vp),
            description=data.descriptions.get(vp) or None,
            views=views,
            objects=_merge_objects(entries),
            candidates=candidates,
        )

    @staticmethod
    def _candidate_text(captions: list[str], entries: list[_ObjectEntry], heading: float) -> str:
        """The current viewpoint's caption of the sector facing the candidate, plus objects within +-30 deg."""
        text = captions[sector_of(heading)].strip()
        near = sorted((abs(wrap_angle(e.heading - heading)), e.name) for e in entries)
        names: list[str] = []
        for diff, name in near:
            if diff > CANDIDATE_OBJECT_WINDOW or len(names) >= MAX_CANDIDATE_OBJECTS:
                break
            if name not in names:
                names.append(name)
        if names:
            listed = ", ".join(names)
            text = f"{text.rstrip(' .')}; objects: {listed}" if text else f"objects: {listed}"
        return text

    # -- episodes --------------------------------------------------------------------------------------------

    def episodes(self, split: str, limit: int | None = None) -> list[Episode]:
        """Episodes of one of SPLITS in dataset order (R2R: three instructions per path, ids "<path_id>_<k>")."""
        if limit is not None and limit < 0:
            raise ValueError(f"limit must be None or a non-negative count, got {limit}")
        with self._lock:
            cached = self._episodes.get(split)
            if cached is None:
                cached = self._load_episodes(split)
                self._episodes[split] = cached
        return list(cached if limit is None else cached[:limit])

    def _load_episodes(self, split: str) -> list[Episode]:
        if split == "mapgpt72":
            return [
                Episode(
                    id=str(item["instr_id"]),
                    dataset=split,
                    scan=item["scan"],
                    instruction=item["instruction"].strip(),
                    path=list(item["path"]),
                    heading=float(item["heading"]),
                    distance=_opt_float(item.get("distance")),
                    path_id=item["path_id"],
                )
                for item in _read_json(self.data_dir / "r2r" / "MapGPT_72_scenes_processed.json")
            ]
        kind, _, name = split.partition(":")
        if kind == "r2r" and name in R2R_SPLITS:
            return [
                Episode(
                    id=f"{item['path_id']}_{k}",
                    dataset=split,
                    scan=item["scan"],
                    instruction=instruction.strip(),
                    path=list(item["path"]),
                    heading=float(item["heading"]),
                    distance=_opt_float(item.get("distance")),
                    path_id=item["path_id"],
                )
                for item in _read_json(self.data_dir / "r2r" / f"R2R_{name}.json")
                for k, instruction in enumerate(item["instructions"])
            ]
        if kind == "reverie" and name in REVERIE_SPLITS:
            items = _read_json(self.data_dir / "reverie" / f"REVERIE_{name}.json")
            targets = self._reverie_targets()
            return [
                Episode(
                    id=f"{item['id']}_{k}",
                    dataset=split,
                    scan=item["scan"],
                    instruction=instruction.strip(),
                    path=list(item["path"]),
                    heading=float(item["heading"]),
                    distance=_opt_float(item.get("distance")),
                    target_viewpoints=targets.get((item["scan"], str(item["objId"])), frozenset()),
                    path_id=item["path_id"],
                )
                for item in items
                for k, instruction in enumerate(item["instructions"])
            ]
        raise ValueError(f"unknown split {split!r}; known splits: {', '.join(SPLITS)}")

    def _reverie_targets(self) -> dict[tuple[str, str], frozenset[str]]:
        """(scan, objId) -> viewpoints whose 3 m object list (BBoxes.json) holds that object."""
        if self._targets is None:
            index: dict[tuple[str, str], set[str]] = defaultdict(set)
            for key, objs in _read_json(self.data_dir / "reverie" / "BBoxes.json").items():
                scan, _, vp = key.rpartition("_")
                for obj_id in objs:
                    index[(scan, str(obj_id))].add(vp)
            self._targets = {k: frozenset(v) for k, v in index.items()}
        return self._targets

    def target_viewpoints(self, scan: str, obj_id: int | str) -> frozenset[str]:
        """Viewpoints of `scan` with REVERIE object `obj_id` within 3 m (empty when none)."""
        with self._lock:
            return self._reverie_targets().get((scan, str(obj_id)), frozenset())


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


def _merge_objects(entries: list[_ObjectEntry]) -> list[SeenObject]:
    """One SeenObject per physical object.

    NavGPT lists an object once per 45-degree sector it spans, each time at a different heading but always at the
    same distance; entries sharing name and distance are merged at their circular-mean heading.
    """
    groups: dict[tuple[str, float], list[float]] = {}
    for e in entries:
        groups.setdefault((e.name, e.distance), []).append(e.heading)
    merged: list[SeenObject] = []
    for (name, distance), headings in groups.items():
        s = sum(math.sin(h) for h in headings)
        c = sum(math.cos(h) for h in headings)
        mean = math.atan2(s, c) % TWO_PI if math.hypot(s, c) > 1e-9 else headings[0]
        merged.append(SeenObject(name=name[:200], heading=mean, distance=distance))
    merged.sort(key=lambda o: (o.distance if o.distance is not None else 0.0, o.name))
    return merged
