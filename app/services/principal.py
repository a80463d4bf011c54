"""Who is calling: a role and a fingerprint of the key (never the key), recorded as the actor of changes."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from app.settings import Role


@dataclass(frozen=True)
class Principal:
    """The caller: its role and a fingerprint of its key (never the key itself), used as `who` in history."""

    role: Role
    key_id: str

    @property
    def actor(self) -> str:
        return f"{self.role}:{self.key_id}"


OPEN = Principal(role="admin", key_id="open")


def fingerprint(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()[:10]
