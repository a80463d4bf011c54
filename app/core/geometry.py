"""Angles in the Matterport3D convention: heading 0 faces +y, positive turns right (clockwise from above)."""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.fmod(angle + math.pi, TWO_PI)
    if wrapped <= 0.0:
        wrapped += TWO_PI
    return wrapped - math.pi


def relative_heading(absolute_heading: float, agent_heading: float) -> float:
    """Heading of a target relative to the agent, in (-pi, pi]; positive is to the agent's right."""
    return wrap_angle(absolute_heading - agent_heading)


def heading_to(src: tuple[float, float, float], dst: tuple[float, float, float]) -> float:
    """Absolute heading from one 3-D position to another (0 = +y, clockwise positive)."""
    return math.atan2(dst[0] - src[0], dst[1] - src[1]) % TWO_PI


def elevation_to(src: tuple[float, float, float], dst: tuple[float, float, float]) -> float:
    """Elevation from one 3-D position to another (positive is up)."""
    horizontal = math.hypot(dst[0] - src[0], dst[1] - src[1])
    return math.atan2(dst[2] - src[2], horizontal)


def direction_word(rel_heading: float) -> str:
    """A coarse egocentric direction word for a relative heading."""
    deg = math.degrees(rel_heading)
    if -22.5 <= deg <= 22.5:
        return "front"
    if 22.5 < deg <= 67.5:
        return "front-right"
    if 67.5 < deg <= 112.5:
        return "right"
    if 112.5 < deg <= 157.5:
        return "back-right"
    if -67.5 <= deg < -22.5:
        return "front-left"
    if -112.5 <= deg < -67.5:
        return "left"
    if -157.5 <= deg < -112.5:
        return "back-left"
    return "behind"


def elevation_word(elevation: float) -> str | None:
    """'up' / 'down' for a clearly sloped move (stairs), otherwise None."""
    if elevation > 0.2:
        return "up"
    if elevation < -0.2:
        return "down"
    return None
