"""Who is calling: a role in a fleet and a fingerprint of the key (never the key), recorded as the actor."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from app.core.fleet import DEFAULT_FLEET
from app.settings import Role


@dataclass(frozen=True)
class Principal:
    """The caller: its role, its fleet, and a fingerprint of its key (never the key itself), used as `who` in
    history. `operator` manages fleets and keys; robot, viewer and admin act inside their own fleet only."""

    role: Role
    key_id: str
    fleet: str = DEFAULT_FLEET
    operator: bool = False

    @property
    def actor(self) -> str:
        return f"{self.role}:{self.key_id}"

    @property
    def is_admin(self) -> bool:
        """Admin of its own fleet."""
        return self.role == "admin"


def is_admin_actor(actor: str) -> bool:
    """Whether a recorded actor (`role:fingerprint`, as `Principal.actor` writes it) was a fleet's admin."""
    return actor.split(":", 1)[0] == "admin"


# Open mode (no keys): everyone is admin of the default fleet and may manage fleets and keys.
OPEN = Principal(role="admin", key_id="open", fleet=DEFAULT_FLEET, operator=True)


def fingerprint(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()[:10]


def key_hash(key: str) -> str:
    """What SQL stores of a key: its SHA-256 (keys are 32+ random bytes, so a plain hash is enough)."""
    return hashlib.sha256(key.encode()).hexdigest()
