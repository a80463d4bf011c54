"""Per-fleet storage quotas: how many sessions, environments and experiences a fleet may hold and how many bytes
its sessions may store. The server's SEVLN_QUOTA_* apply unless an operator set the fleet's own. A quota is
checked from a read before the write that would pass it (a burst of concurrent writes may overshoot it by a
few); what is over it is refused with 409 `QuotaExceeded`, and nothing already stored is touched."""

from __future__ import annotations

from typing import Literal

from sqlalchemy import func, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.engine import Database
from app.db.models import EnvironmentRow, ExperienceRow, SessionRow
from app.services.errors import QuotaExceeded
from app.services.fleets import repository as fleets_repo
from app.settings import Settings

Quota = Literal["sessions", "environments", "experiences", "bytes"]
WHAT = {
    "sessions": "sessions",
    "environments": "environments",
    "experiences": "experiences",
    "bytes": "bytes of stored sessions",
}


def server_quotas(settings: Settings) -> dict[str, int]:
    return {
        "sessions": settings.quota_sessions,
        "environments": settings.quota_environments,
        "experiences": settings.quota_experiences,
        "bytes": settings.quota_bytes,
    }


async def usage(db: AsyncSession, fleet: str, quota: Quota) -> int:
    """What the fleet holds now of one quota."""
    if quota == "bytes":
        stmt = select(func.coalesce(func.sum(SessionRow.stored_bytes), 0)).where(SessionRow.fleet_id == fleet)
    else:
        column = {
            "sessions": SessionRow.fleet_id,
            "environments": EnvironmentRow.fleet_id,
            "experiences": ExperienceRow.fleet_id,
        }[quota]
        stmt = select(func.count()).where(column == fleet)
    return int((await db.execute(stmt)).scalar_one())


class FleetQuotaCheck:
    """Refuses a write that would take a fleet past one of its quotas."""

    def __init__(self, db: Database, settings: Settings) -> None:
        self.db = db
        self.settings = settings

    async def limits(self, db: AsyncSession, fleet: str) -> dict[str, int]:
        row = await fleets_repo.get_fleet(db, fleet)
        return {**server_quotas(self.settings), **((row.quotas or {}) if row is not None else {})}

    async def room(self, fleet: str, quota: Quota) -> int:
        """How many more of `quota` the fleet may add (0 when it is at or over it)."""
        async with self.db() as db:
            limit = (await self.limits(db, fleet))[quota]
            return max(0, limit - await usage(db, fleet, quota))

    async def require(self, fleet: str, *quotas: Quota, adding: int = 1) -> None:
        """Raise QuotaExceeded unless the fleet may add `adding` more of each quota (bytes: is under it)."""
        async with self.db() as db:
            limits = await self.limits(db, fleet)
            for quota in quotas:
                used, limit = await usage(db, fleet, quota), limits[quota]
                over = used >= limit if quota == "bytes" else used + adding > limit
                if over:
                    raise QuotaExceeded(
                        f"Fleet '{fleet}' holds {used} {WHAT[quota]}, its quota of {limit} "
                        f"(SEVLN_QUOTA_{quota.upper()}, or the fleet's own set by an operator); delete some "
                        "or ask an operator to raise it. Nothing was stored."
                    )
