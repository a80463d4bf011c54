"""A small hand-built house for API tests: a graph with captions, and robot observations computed from it."""

from __future__ import annotations

import math
from typing import Any

from app.core.geometry import heading_to

POSITIONS: dict[str, tuple[float, float, float]] = {
    "hall0": (0.0, 0.0, 1.5),
    "hall1": (0.0, 3.0, 1.5),
    "door": (0.0, 6.0, 1.5),
    "kitchen": (0.0, 9.0, 1.5),
    "living": (3.0, 3.0, 1.5),
    "sofa": (6.0, 3.0, 1.5),
    "bath": (-3.0, 0.0, 1.5),
}
EDGES = [
    ("hall0", "hall1"),
    ("hall1", "door"),
    ("door", "kitchen"),
    ("hall1", "living"),
    ("living", "sofa"),
    ("hall0", "bath"),
]
CAPTIONS = {
    "hall0": "a narrow hallway with white walls and a framed painting",
    "hall1": "a hallway junction with a rug and an arched opening",
    "door": "a kitchen door with a glass panel",
    "kitchen": "a kitchen with a stove, a refrigerator and a kitchen counter",
    "living": "a living room with a sofa and a coffee table",
    "sofa": "a grey sofa next to a lamp and a window",
    "bath": "a bathroom with a bathtub and a mirror",
}
INSTRUCTION = "Walk down the hallway, go through the kitchen door and stop in the kitchen next to the stove."
REFERENCE = ["hall0", "hall1", "door", "kitchen"]


def neighbours(vp: str) -> list[str]:
    return [b if a == vp else a for a, b in EDGES if vp in (a, b)]


def environment() -> dict[str, Any]:
    return {
        "nodes": [{"id": k, "position": list(v)} for k, v in POSITIONS.items()],
        "edges": [list(e) for e in EDGES],
    }


def observation(vp: str, heading: float = 0.0) -> dict[str, Any]:
    """What a text-only robot reports standing at `vp` (absolute headings)."""
    here = POSITIONS[vp]
    return {
        "viewpoint_id": vp,
        "heading": heading,
        "elevation": 0.0,
        "position": list(here),
        "description": CAPTIONS[vp],
        "views": [{"heading": 0.0, "elevation": 0.0, "text": CAPTIONS[vp], "image": None}],
        "objects": [],
        "candidates": [
            {
                "viewpoint_id": n,
                "heading": heading_to(here, POSITIONS[n]),
                "elevation": 0.0,
                "distance": math.dist(here, POSITIONS[n]),
                "text": CAPTIONS[n],
                "image": None,
                "position": list(POSITIONS[n]),
            }
            for n in neighbours(vp)
        ],
    }


def heading_after(src: str, dst: str) -> float:
    return heading_to(POSITIONS[src], POSITIONS[dst])
