"""Perception text: turn an observation (absolute angles) into D_t and egocentric candidate lines."""

from __future__ import annotations

import math
from dataclasses import dataclass

from app.core.geometry import direction_word, elevation_word, relative_heading
from app.core.observation import Candidate, Observation


@dataclass(frozen=True)
class CandidateLine:
    """One navigable candidate as the agent sees it: direction relative to its own heading."""

    viewpoint_id: str
    relative_heading: float
    direction: str
    vertical: str | None
    distance: float | None
    text: str

    def render(self) -> str:
        """e.g. "front-left 35°, up, 1.2 m: a staircase with a wooden rail"."""
        deg = abs(round(math.degrees(self.relative_heading)))
        parts = [f"{self.direction} {deg}°"]
        if self.vertical:
            parts.append(self.vertical)
        if self.distance is not None:
            parts.append(f"{self.distance:.1f} m")
        head = ", ".join(parts)
        return f"{head}: {self.text}" if self.text else head


def candidate_line(candidate: Candidate, agent_heading: float) -> CandidateLine:
    rel = relative_heading(candidate.heading, agent_heading)
    return CandidateLine(
        viewpoint_id=candidate.viewpoint_id,
        relative_heading=rel,
        direction=direction_word(rel),
        vertical=elevation_word(candidate.elevation),
        distance=candidate.distance,
        text=(candidate.text or "").strip(),
    )


def candidate_lines(observation: Observation) -> list[CandidateLine]:
    """One line per candidate, in the order the robot listed them."""
    return [candidate_line(c, observation.heading) for c in observation.candidates]


def scene_description(observation: Observation, *, max_views: int = 8, max_objects: int = 12) -> str:
    """D_t from text: the overall description, the captioned views by egocentric direction, nearby objects."""
    parts: list[str] = []
    if observation.description and observation.description.strip():
        parts.append(observation.description.strip())
    views = [(v.heading, v.text.strip()) for v in observation.views if v.text and v.text.strip()]
    for heading, text in views[:max_views]:
        parts.append(f"{direction_word(relative_heading(heading, observation.heading))}: {text}")
    if observation.objects:
        names: list[str] = []
        for obj in sorted(observation.objects, key=lambda o: o.distance if o.distance is not None else 99.0):
            if obj.name not in names:
                names.append(obj.name)
        parts.append("nearby objects: " + ", ".join(names[:max_objects]))
    return "\n".join(parts) if parts else "no description available"


def has_images(observation: Observation) -> bool:
    """True when the robot sent images that a vision model could caption through S_M."""
    return any(v.image for v in observation.views) or any(c.image for c in observation.candidates)
