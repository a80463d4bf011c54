"""Contract bodies of fleets and API keys."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.core.fleet import FLEET_ID_PATTERN

KeyRole = Literal["robot", "viewer", "admin", "operator"]


Admission = Literal["verified", "open"]
ADMISSION_HELP = (
    "Which new experiences land active in this fleet: `verified` only server-scored ones without a comment "
    "(the rest wait quarantined for an admin), `open` all; null: the server's SEVLN_EXPERIENCE_ADMISSION."
)


class FleetQuotas(BaseModel):
    """An operator's overrides of the server's per-fleet quotas (SEVLN_QUOTA_*); a field left out or null keeps
    the server's value."""

    model_config = ConfigDict(extra="forbid")

    sessions: int | None = Field(default=None, ge=0, description="Sessions the fleet may hold.")
    environments: int | None = Field(default=None, ge=0, description="Environments the fleet may register.")
    experiences: int | None = Field(default=None, ge=0, description="Experiences the fleet may hold.")
    bytes: int | None = Field(
        default=None, ge=0, description="Bytes the fleet's sessions may store (steps, responses, metadata)."
    )


class FleetCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=FLEET_ID_PATTERN, description="Lower-case letters, digits and dashes (≤ 24).")
    name: str = Field(default="", max_length=200)
    admission: Admission | None = Field(default=None, description=ADMISSION_HELP)


class FleetPatch(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(default=None, max_length=200)
    admission: Admission | None = Field(default=None, description=ADMISSION_HELP)
    quotas: FleetQuotas | None = Field(
        default=None,
        description="Operator only: this fleet's quotas (null: the server's SEVLN_QUOTA_* for every one).",
    )


class FleetOut(BaseModel):
    id: str
    name: str
    admission: Admission | None = None
    quotas: FleetQuotas | None = Field(
        default=None, description="The operator's overrides of the server's quotas (null: none)."
    )
    created_by: str
    created_at: datetime


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    role: KeyRole = Field(description="operator keys can be created by an operator only.")
    label: str = Field(default="", max_length=200, description="Who or what holds the key (free text, data).")


class KeyOut(BaseModel):
    """A key as listed: never its secret, only the fingerprint that history rows name as the actor."""

    id: str
    fleet_id: str
    role: KeyRole
    label: str
    fingerprint: str
    created_by: str
    created_at: datetime
    rotated_at: datetime | None = None
    revoked_at: datetime | None = None


class KeySecret(KeyOut):
    """A new or rotated key with its secret: shown once, stored only as a hash."""

    key: str = Field(description="Send as 'Authorization: Bearer <key>'. Not retrievable later.")


class Caller(BaseModel):
    """Who the key is: its role, its fleet and its fingerprint."""

    role: KeyRole
    fleet_id: str
    fingerprint: str
    operator: bool
