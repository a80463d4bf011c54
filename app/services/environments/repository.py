"""Registered navigation graphs, their current version and every earlier one."""

from __future__ import annotations

from sqlalchemy import bindparam, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import EnvironmentRow, EnvironmentVersionRow

_VERSION = select(EnvironmentRow.version).where(
    EnvironmentRow.fleet_id == bindparam("fleet"), EnvironmentRow.id == bindparam("environment_id")
)


async def get(
    db: AsyncSession, fleet: str, environment_id: str, *, for_update: bool = False
) -> EnvironmentRow | None:
    return await db.get(EnvironmentRow, (fleet, environment_id), with_for_update=for_update)


async def current_version(db: AsyncSession, fleet: str, environment_id: str) -> int | None:
    """The version of the fleet's environment now, without reading its graph (None: not registered)."""
    params = {"fleet": fleet, "environment_id": environment_id}
    return (await db.execute(_VERSION, params)).scalar_one_or_none()


async def get_version(
    db: AsyncSession, fleet: str, environment_id: str, version: int
) -> EnvironmentVersionRow | None:
    return await db.get(EnvironmentVersionRow, (fleet, environment_id, version))
