"""Curating experiences one at a time: create, read, list, edit, retire and delete, each change with its history
row, and the writes reflection makes inside its own transaction."""

from __future__ import annotations

import uuid

from sqlalchemy import delete as sql_delete
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.experience import Experience
from app.db.models import ExperienceHistoryRow, ExperienceRow, utcnow
from app.services.errors import Conflict, Invalid, NotFound, VersionMismatch
from app.services.experiences import repository as repo
from app.services.experiences.index_sync import IndexSync
from app.services.experiences.rows import body_of, fill_row, new_row, to_experience
from app.services.experiences.schemas import ExperienceCreate, ExperiencePatch, HistoryEntry
from app.services.paging import BadCursor, Page, split_page
from app.services.principal import Principal


class Curation(IndexSync):
    """One experience at a time; every change leaves a history row and an outbox mark the sync then handles."""

    # -- writes inside a caller's transaction -------------------------------------------------------------
    async def insert(
        self,
        db: AsyncSession,
        exp: Experience,
        *,
        fleet: str,
        actor: str,
        action: str = "created",
        flush: bool = True,
    ) -> ExperienceRow:
        """Add a new experience row of the fleet and its history entry (no index write, no commit)."""
        row = new_row(exp, fleet)
        db.add(row)
        db.add(
            ExperienceHistoryRow(
                fleet_id=fleet,
                experience_id=exp.id,
                version=exp.version,
                action=action,
                actor=actor,
                at=utcnow(),
                changes={"fields": sorted(body_of(exp))},
                snapshot=body_of(exp),
            )
        )
        if flush:
            await db.flush()
        return row

    async def insert_if_absent(self, db: AsyncSession, exp: Experience, *, fleet: str, actor: str) -> bool:
        """Idempotent store of a reflection result: True when the experience was new."""
        if await repo.get(db, fleet, exp.id) is not None:
            return False
        await self.insert(db, exp, fleet=fleet, actor=actor)
        return True

    # -- endpoints ----------------------------------------------------------------------------------------
    async def create(self, body: ExperienceCreate, principal: Principal) -> Experience:
        now = utcnow()
        data = body.model_dump(exclude={"id"})
        exp = Experience(
            id=body.id or f"exp_{uuid.uuid4().hex[:24]}", version=1, created_at=now, updated_at=now, **data
        )
        fleet = principal.fleet
        if self.quotas is not None:
            await self.quotas.require(fleet, "experiences")
        vectors = await self.embed([exp])
        async with self.db.begin() as db:
            if await repo.get(db, fleet, exp.id) is not None:
                raise Conflict(f"An experience with id {exp.id} already exists.")
            await self.insert(db, exp, fleet=fleet, actor=principal.actor)
            await self.mark(db, [exp.id], fleet=fleet)
        await self.sync_index([exp.id], fleet=fleet, written=[exp], embedded=vectors)
        return exp

    async def get(self, experience_id: str, principal: Principal) -> Experience:
        async with self.db() as db:
            row = await repo.get(db, principal.fleet, experience_id)
        if row is None:
            raise NotFound(f"There is no experience {experience_id}.")
        return to_experience(row)

    async def page(
        self, principal: Principal, *, limit: int, cursor: str | None, **filters: str | None
    ) -> Page[Experience]:
        try:
            async with self.db() as db:
                rows = await repo.page(db, fleet=principal.fleet, limit=limit + 1, cursor=cursor, **filters)
        except BadCursor as exc:
            raise Invalid("The cursor is not one this server issued.") from exc
        rows, nxt = split_page(rows, limit)
        return Page[Experience](items=[to_experience(r) for r in rows], next_cursor=nxt)

    async def patch(self, experience_id: str, body: ExperiencePatch, principal: Principal) -> Experience:
        fleet = principal.fleet
        async with self.db.begin() as db:
            row = await repo.get(db, fleet, experience_id, for_update=True)
            if row is None:
                raise NotFound(f"There is no experience {experience_id}.")
            if body.version is not None and body.version != row.version:
                raise VersionMismatch(
                    f"Experience {experience_id} is at version {row.version}, not {body.version}; "
                    "reload it and try again."
                )
            current = to_experience(row)
            before = body_of(current)
            updates = {k: getattr(body, k) for k in body.model_fields_set if k != "version"}
            candidate = current.model_copy(update=updates)
            after = body_of(Experience.model_validate(body_of(candidate)))
            changes = {k: {"from": before[k], "to": after[k]} for k in updates if before[k] != after[k]}
            if not changes:
                return current
            updated = Experience.model_validate(
                {**after, "version": current.version + 1, "updated_at": utcnow().isoformat()}
            )
            fill_row(row, updated)
            action = "status" if set(changes) == {"status"} else "updated"
            db.add(
                ExperienceHistoryRow(
                    fleet_id=fleet,
                    experience_id=experience_id,
                    version=updated.version,
                    action=action,
                    actor=principal.actor,
                    at=updated.updated_at,
                    changes=changes,
                    snapshot=body_of(updated),
                )
            )
            await self.mark(db, [experience_id], fleet=fleet)
        await self.sync_index([experience_id], fleet=fleet, written=[updated])
        return updated

    async def delete(self, experience_id: str, principal: Principal) -> None:
        fleet = principal.fleet
        async with self.db.begin() as db:
            row = await repo.get(db, fleet, experience_id, for_update=True)
            if row is None:
                raise NotFound(f"There is no experience {experience_id}.")
            snapshot = dict(row.body)
            db.add(
                ExperienceHistoryRow(
                    fleet_id=fleet,
                    experience_id=experience_id,
                    version=row.version,
                    action="deleted",
                    actor=principal.actor,
                    at=utcnow(),
                    changes={},
                    snapshot=snapshot,
                )
            )
            await db.execute(
                sql_delete(ExperienceRow).where(
                    ExperienceRow.fleet_id == fleet, ExperienceRow.id == experience_id
                )
            )
            await self.mark(db, [experience_id], fleet=fleet)
        await self.sync_index([experience_id], fleet=fleet)

    async def history(self, experience_id: str, principal: Principal) -> list[HistoryEntry]:
        async with self.db() as db:
            rows = await repo.history(db, principal.fleet, experience_id)
        if not rows:
            raise NotFound(f"There is no experience {experience_id} and no history of one.")
        return [
            HistoryEntry(
                id=r.id,
                experience_id=r.experience_id,
                version=r.version,
                action=r.action,  # type: ignore[arg-type]
                actor=r.actor,
                at=r.at,
                changes=r.changes,
                snapshot=r.snapshot,
            )
            for r in rows
        ]
