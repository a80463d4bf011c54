"""Fleets and API keys in SQL."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import ApiKeyRow, FleetRow


async def get_fleet(db: AsyncSession, fleet_id: str) -> FleetRow | None:
    return await db.get(FleetRow, fleet_id)


async def fleets(db: AsyncSession, only: str | None = None) -> Sequence[FleetRow]:
    stmt = select(FleetRow).order_by(FleetRow.created_at, FleetRow.id)
    if only is not None:
        stmt = stmt.where(FleetRow.id == only)
    return (await db.execute(stmt)).scalars().all()


async def key_by_hash(db: AsyncSession, digest: str) -> ApiKeyRow | None:
    stmt = select(ApiKeyRow).where(ApiKeyRow.key_hash == digest, ApiKeyRow.revoked_at.is_(None))
    return (await db.execute(stmt)).scalar_one_or_none()


async def key(db: AsyncSession, fleet_id: str, key_id: str) -> ApiKeyRow | None:
    row = await db.get(ApiKeyRow, key_id)
    return row if row is not None and row.fleet_id == fleet_id else None


async def keys(db: AsyncSession, fleet_id: str) -> Sequence[ApiKeyRow]:
    stmt = (
        select(ApiKeyRow).where(ApiKeyRow.fleet_id == fleet_id).order_by(ApiKeyRow.created_at, ApiKeyRow.id)
    )
    return (await db.execute(stmt)).scalars().all()
