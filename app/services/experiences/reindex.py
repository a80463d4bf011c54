"""Rebuilding every fleet's vector indexes from SQL (`sevln reindex`), and checking how far they differ from it
(`sevln reindex --check`)."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass, field

from app.core.fleet import DEFAULT_FLEET
from app.core.retrieval import ExperienceRetriever
from app.services.errors import Unavailable
from app.services.experiences import repository as repo
from app.services.experiences.index_sync import IndexSync
from app.services.experiences.rows import to_experience
from app.services.paging import encode_cursor


class Reindex(IndexSync):
    """Rebuild and check the vector indexes of every fleet against SQL."""

    async def _fleets(self) -> list[str]:
        """The fleets with experiences in SQL or indexes open in this process (the default always)."""
        async with self.db() as db:
            in_sql = await repo.fleets(db)
        return sorted({DEFAULT_FLEET, *in_sql, *(f for f, _ in self.retrievers.all())})

    async def reindex(self, *, batch: int = 256) -> int:
        """Rebuild every fleet's vector indexes (experiences and lessons) from SQL (every status; they keep
        `active`); the outbox marks taken before it started are then handled."""
        async with self.db() as db:
            before = await repo.marks(db, None, None, limit=2**31 - 1)
        total = 0
        for fleet in await self._fleets():
            retriever = await self.retrievers.get(fleet)
            for index in (retriever.index, retriever.lessons):
                clear = getattr(index, "clear", None)
                if clear is not None:
                    await asyncio.to_thread(clear)
            cursor: str | None = None
            while True:
                async with self.db() as db:
                    rows = await repo.page(db, fleet=fleet, limit=batch, cursor=cursor)
                if not rows:
                    break
                await self.index_upsert([to_experience(r) for r in rows], fleet=fleet)
                total += len(rows)
                cursor = encode_cursor(rows[-1].created_at, rows[-1].id)
        async with self.db.begin() as db:
            await repo.unmark(db, [mark_id for mark_id, _, _ in before])
        return total

    async def _lesson_divergence(
        self, fleet: str, retriever: ExperienceRetriever, active: dict[str, int]
    ) -> list[str]:
        """Experiences of the fleet whose indexed lessons differ from SQL's: another number of lessons, another
        version (records written before they carried one are compared by number only), or lessons left for an
        experience SQL does not hold active."""
        entries = getattr(retriever.lessons, "entries", None)
        if entries is None:
            return []  # no lesson index, or one that cannot list its entries
        async with self.db() as db:
            counts = await repo.lesson_counts(db, fleet)
        try:
            indexed: dict[str, tuple[int, int]] = await asyncio.to_thread(entries)
        except Exception as exc:  # noqa: BLE001
            raise Unavailable(f"The lesson index is unavailable ({type(exc).__name__}: {exc}).") from exc
        differ = [i for i in indexed if i not in active]
        for i, want in counts.items():
            have, version = indexed.get(i, (0, 0))
            if have != want or (have and version and version != active.get(i)):
                differ.append(i)
        return differ

    async def divergence(self) -> Divergence:
        """How each fleet's experience index differs from SQL: active experiences it lacks, entries SQL does not
        hold active (deleted, quarantined, archived), entries at another version; and the outbox marks pending.
        Ids of fleets other than the default are written `fleet/id`."""
        missing: list[str] = []
        extra: list[str] = []
        stale: list[str] = []
        lessons_differ: list[str] = []
        sql_active = indexed_total = 0
        async with self.db() as db:
            pending = await repo.pending_marks(db)
        for fleet in await self._fleets():
            retriever = await self.retrievers.get(fleet)
            versions = getattr(retriever.index, "versions", None)
            if versions is None:
                raise Unavailable("This experience index cannot list its entries.")
            async with self.db() as db:
                state = await repo.index_state(db, fleet)
            try:
                indexed: dict[str, int] = await asyncio.to_thread(versions)
            except Exception as exc:  # noqa: BLE001
                raise Unavailable(
                    f"The experience index is unavailable ({type(exc).__name__}: {exc})."
                ) from exc
            active = {i: v for i, (status, v) in state.items() if status == "active"}

            def named(ids: Sequence[str], fleet: str = fleet) -> list[str]:
                return sorted(ids) if fleet == DEFAULT_FLEET else sorted(f"{fleet}/{i}" for i in ids)

            missing += named([i for i in active if i not in indexed])
            extra += named([i for i in indexed if i not in active])
            stale += named([i for i in indexed if i in active and indexed[i] != active[i]])
            sql_active += len(active)
            indexed_total += len(indexed)
            lessons_differ += named(await self._lesson_divergence(fleet, retriever, active))
        return Divergence(
            missing=missing,
            extra=extra,
            stale=stale,
            lessons_differ=lessons_differ,
            pending_marks=pending,
            sql_active=sql_active,
            indexed=indexed_total,
        )


@dataclass(frozen=True)
class Divergence:
    """`sevln reindex --check`: ids by kind of difference between SQL and the experience index, and the
    experiences whose lessons the lesson index holds otherwise than SQL (another count, another version, or
    lessons of an experience SQL does not hold active)."""

    missing: list[str]
    extra: list[str]
    stale: list[str]
    pending_marks: int
    sql_active: int
    indexed: int
    lessons_differ: list[str] = field(default_factory=list)

    @property
    def consistent(self) -> bool:
        return not (self.missing or self.extra or self.stale or self.lessons_differ)
