"""Evaluation protocols: dataset order, and leakage-free retrieval from other paths or other scans.

Under `other-paths` an episode may not retrieve experience (or lessons) written for the same reference path (R2R
has three instructions per path); under `other-scans` none written in the same scan. The server enforces it: the
session's `config.exclude` (app.core.episode.Exclusion) names the episode's scan, and under other-paths its path,
and retrieval drops what it excludes *before* the top-N cut, so an episode still gets N shots when N clean ones
exist; in-process and over HTTP alike. Each episode's retrieved experiences are checked again afterwards (the
report's `leaked`, which must stay 0).
"""

from __future__ import annotations

from dataclasses import dataclass

from app.core.episode import Exclusion
from app.core.experience import Experience
from app.sim.world import Episode
from bench.config import LeakProtocol


@dataclass(frozen=True)
class Origin:
    """Where an experience came from: its scan and reference path (None when unknown)."""

    scan: str | None
    path_id: str | None


def origin_of(exp: Experience) -> Origin:
    """The origin recorded on an experience (environment_id; metadata.path_id, which reflection records from
    the session's metadata or the in-process runner's episode)."""
    path = exp.metadata.get("path_id")
    return Origin(exp.environment_id, None if path is None else str(path))


def exclusion_for(protocol: LeakProtocol, episode: Episode) -> Exclusion | None:
    """What the episode's session must not retrieve under the protocol (None under dataset order)."""
    if protocol == "dataset-order":
        return None
    if protocol == "other-scans":
        return Exclusion(environment_id=episode.scan)
    return Exclusion(environment_id=episode.scan, path_id=str(episode.path_id))


def is_leak(protocol: LeakProtocol, episode: Episode, origin: Origin) -> bool:
    """True when the protocol forbids this episode from retrieving experience of this origin (an experience of
    unknown path in the episode's scan counts as a leak under other-paths: it cannot be shown to be another's)."""
    exclusion = exclusion_for(protocol, episode)
    return exclusion is not None and exclusion.excludes(origin.scan, origin.path_id)
