"""Experience curation: SQL is the system of record (with history); the Chroma index follows every change.
Everything is of one fleet: the caller's, whose rows (keyed by fleet and id) and indexes (its own collections)
are the only ones a call reads or writes."""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import uuid
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError
from sqlalchemy import delete as sql_delete
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.agent import NavigationAgent
from app.core.experience import Experience
from app.core.fleet import DEFAULT_FLEET
from app.core.retrieval import ExperienceRetriever, FleetRetrievers
from app.db.engine import Database
from app.db.models import ExperienceHistoryRow, ExperienceRow, utcnow
from app.services.bulk_lane import BulkLane
from app.services.errors import (
    Conflict,
    Invalid,
    NotFound,
    PayloadTooLarge,
    Unavailable,
    VersionMismatch,
    validation_sentence,
)
from app.services.experiences import repository as repo
from app.services.experiences.schemas import (
    ExperienceCreate,
    ExperienceImport,
    ExperiencePatch,
    HistoryEntry,
    ImportResult,
    SearchHit,
    SearchIn,
)
from app.services.paging import BadCursor, Page, encode_cursor
from app.services.principal import Principal

EXPORT_BATCH = 500
INDEX_PIECE = 64  # experiences per index write (far under Chroma's max batch; a short hold of its lock)
# An import's index write: Chroma's upsert holds the GIL throughout (~17 ms for 8 experiences), so keep it short.
BULK_INDEX_PIECE = 8
VALIDATE_PIECE = 32  # import lines validated per call (pydantic holds the GIL too)
SYNC_BATCH = 500  # outbox marks handled per round of a sync
log = logging.getLogger(__name__)


def to_experience(row: ExperienceRow) -> Experience:
    return Experience.model_validate(row.body)


def _dump(exp: Experience) -> dict[str, Any]:
    return exp.model_dump(mode="json")


def _apply(row: ExperienceRow, exp: Experience) -> None:
    row.status = exp.status
    row.version = exp.version
    row.instruction = exp.instruction
    row.landmark_tags = repo.landmark_tags(exp.landmarks)
    row.environment_id = exp.environment_id
    row.source_session_id = exp.source_session_id
    row.body = _dump(exp)
    row.created_at = exp.created_at
    row.updated_at = exp.updated_at


def new_row(exp: Experience, fleet: str) -> ExperienceRow:
    row = ExperienceRow(fleet_id=fleet, id=exp.id)
    _apply(row, exp)
    return row


@dataclass(frozen=True)
class Embedded:
    """Experiences with the vectors that index them: one key each, and one key vector per lesson."""

    experiences: list[Experience]
    keys: np.ndarray
    lessons: list[list[np.ndarray]]

    def subset(self, ids: Sequence[str]) -> Embedded:
        """The same, for these ids only, in their order."""
        at = {e.id: i for i, e in enumerate(self.experiences)}
        rows = [at[i] for i in ids]
        return Embedded(
            [self.experiences[r] for r in rows],
            self.keys[rows] if rows else self.keys[:0],
            [self.lessons[r] for r in rows],
        )


class ExperienceService:
    """Create, edit, retire, search, export and import experiences; every change leaves a history row."""

    def __init__(
        self,
        *,
        db: Database,
        retrievers: FleetRetrievers,
        agent: NavigationAgent,
    ) -> None:
        self.db = db
        self.retrievers = retrievers
        self.retriever = retrievers.default  # its embedder is the one every fleet shares
        self.agent = agent
        self._sync_lock = asyncio.Lock()
        self._behind = False
        self._lane = BulkLane()  # an import's blocking work, paced so robots keep the interpreter

    # -- index ------------------------------------------------------------------------------------------
    async def embed(self, experiences: Sequence[Experience], *, bulk: bool = False) -> Embedded:
        """The vectors that index experiences (keys, and their lessons' keys), computed off the loop: do it
        before taking the write lock. `bulk` (an import): through the embedder's bulk process, from the bulk-lane
        thread."""
        exps = list(experiences)

        def run() -> Embedded:
            return Embedded(
                exps,
                self.retriever.vectors(exps, bulk=bulk),
                self.retriever.lesson_vectors(exps, bulk=bulk),
            )

        return await (self._lane.wait(run) if bulk else asyncio.to_thread(run))

    async def index_upsert(
        self,
        experiences: Sequence[Experience],
        embedded: Embedded | None = None,
        *,
        fleet: str = DEFAULT_FLEET,
        bulk: bool = False,
        fresh: bool = False,
    ) -> None:
        """Upsert experiences (their retrieval view) and their lessons into the vector indexes, embedding first
        unless `embedded` is given (blocking work off the loop), INDEX_PIECE at a time: the index's lock is
        held for one small write at once, so a robot's retrieval never waits for a whole import batch.
        `bulk` (an import) writes BULK_INDEX_PIECE at a time from the paced bulk lane; `fresh`: the caller just
        created them, so no lesson of theirs is indexed (LessonIndex.upsert)."""
        if not experiences:
            return
        exps = list(experiences)
        try:
            retriever = await self.retrievers.get(fleet)
            batch = (
                embedded.subset([e.id for e in exps])
                if embedded is not None
                else await self.embed(exps, bulk=bulk)
            )
            piece_size = BULK_INDEX_PIECE if bulk else INDEX_PIECE
            # Forgotten once, after the last piece.
            write = functools.partial(retriever.write, forget=False, fresh=fresh)
            try:
                for start in range(0, len(exps), piece_size):
                    end = start + piece_size
                    piece = (exps[start:end], batch.keys[start:end], batch.lessons[start:end])
                    await (self._lane.run(write, *piece) if bulk else asyncio.to_thread(write, *piece))
            finally:
                # Version 1 was never indexed in another form: its lessons are only added, none removed, so
                # robots' remembered lesson queries are forgotten only where a new lesson would enter them.
                if all(e.version == 1 for e in exps):
                    await asyncio.to_thread(retriever.forget_lessons_beaten, exps, batch.lessons)
                else:
                    retriever.forget_lessons()
        except Exception as exc:  # noqa: BLE001 - any index failure is reported as one 503
            raise Unavailable(f"The experience index is unavailable ({type(exc).__name__}: {exc}).") from exc

    async def index_delete(self, ids: Sequence[str], *, fleet: str = DEFAULT_FLEET) -> None:
        def run(retriever: ExperienceRetriever) -> None:
            retriever.index.delete(list(ids))
            if retriever.lessons is not None:
                retriever.lessons.delete(list(ids))
            retriever.forget_lessons()

        try:
            await asyncio.to_thread(run, await self.retrievers.get(fleet))
        except Exception as exc:  # noqa: BLE001
            raise Unavailable(f"The experience index is unavailable ({type(exc).__name__}: {exc}).") from exc

    # -- record first, index second (docs/service.md) -------------------------------------------------------
    async def mark(self, db: AsyncSession, ids: Sequence[str], *, fleet: str = DEFAULT_FLEET) -> None:
        """Note, in the caller's transaction, that these experiences' index entries must follow SQL."""
        await repo.mark(db, fleet, ids)

    async def sync_index(
        self,
        ids: Sequence[str] | None = None,
        *,
        fleet: str = DEFAULT_FLEET,
        written: Sequence[Experience] = (),
        embedded: Embedded | None = None,
        strict: bool = False,
        bulk: bool = False,
    ) -> int:
        """Bring the index in line with SQL for the marked experiences — these ids of `fleet`, or every marked
        one of every fleet — and
        drop the marks it handled; returns how many experiences it looked at. `written` (with `embedded`, their
        vectors) are what the caller just committed: used as they are when SQL still holds that version. An
        index failure leaves the marks for the next sync (start-up, or the next one here) and raises only when
        `strict`. `bulk` (an import) writes from the paced bulk lane."""
        async with self._sync_lock:
            try:
                if self._behind and ids is not None:  # an earlier sync failed: catch up on its marks first
                    await self._sync_marked(None, None, (), None, bulk)
                return await self._sync_marked(
                    fleet if ids is not None else None, ids, written, embedded, bulk
                )
            except Unavailable as exc:
                self._behind = True
                log.warning("the experience index is behind SQL until the next sync: %s", exc.detail)
                if strict:
                    raise
                return 0

    async def _sync_marked(
        self,
        fleet: str | None,
        ids: Sequence[str] | None,
        written: Sequence[Experience],
        embedded: Embedded | None,
        bulk: bool = False,
    ) -> int:
        seen = 0
        while True:
            async with self.db() as db:
                marks = await repo.marks(db, fleet, ids, limit=SYNC_BATCH)
            if not marks:
                if ids is None:
                    self._behind = False
                return seen
            by_fleet: dict[str, set[str]] = {}
            for _, mark_fleet, experience_id in marks:
                by_fleet.setdefault(mark_fleet, set()).add(experience_id)
            for mark_fleet, targets in by_fleet.items():
                await self._sync_fleet(
                    mark_fleet, targets, written if mark_fleet == fleet else (), embedded, bulk
                )
                seen += len(targets)
            async with self.db.begin() as db:
                await repo.unmark(db, [mark_id for mark_id, _, _ in marks])
            if ids is not None and len(marks) < SYNC_BATCH:
                return seen

    async def _sync_fleet(
        self,
        fleet: str,
        targets: set[str],
        written: Sequence[Experience],
        embedded: Embedded | None,
        bulk: bool = False,
    ) -> None:
        """Make the fleet's index hold what SQL holds for these experiences."""
        async with self.db() as db:
            versions = await repo.versions(db, fleet, sorted(targets))
            mine = {e.id: e for e in written if e.id in targets and versions.get(e.id) == e.version}
            others = [i for i in targets if i in versions and i not in mine]
            loaded = [to_experience(r) for r in (await repo.get_many(db, fleet, others, lock=False)).values()]
        absent = sorted(i for i in targets if i not in versions)
        if mine:
            vectors = embedded.subset(list(mine)) if embedded is not None else None
            # What the caller just created (version 1) has no lessons indexed: a mark left by an earlier failed
            # write of the same id is handled as `loaded` first (sync_index's catch-up), never here.
            fresh = all(e.version == 1 for e in mine.values())
            await self.index_upsert(list(mine.values()), vectors, fleet=fleet, bulk=bulk, fresh=fresh)
        if loaded:
            await self.index_upsert(loaded, fleet=fleet, bulk=bulk)
        if absent:
            await self.index_delete(absent, fleet=fleet)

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
                changes={"fields": sorted(_dump(exp))},
                snapshot=_dump(exp),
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
        vectors = await self.embed([exp])
        fleet = principal.fleet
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
        more = len(rows) > limit
        rows = rows[:limit]
        nxt = encode_cursor(rows[-1].created_at, rows[-1].id) if more and rows else None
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
            before = _dump(current)
            updates = {k: getattr(body, k) for k in body.model_fields_set if k != "version"}
            candidate = current.model_copy(update=updates)
            after = _dump(Experience.model_validate(_dump(candidate)))
            changes = {k: {"from": before[k], "to": after[k]} for k in updates if before[k] != after[k]}
            if not changes:
                return current
            updated = Experience.model_validate(
                {**after, "version": current.version + 1, "updated_at": utcnow().isoformat()}
            )
            _apply(row, updated)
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
                    snapshot=_dump(updated),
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

    async def search(self, body: SearchIn, principal: Principal) -> list[SearchHit]:
        landmarks = body.landmarks if body.landmarks else await self.agent.extract_landmarks(body.query)
        fleet = principal.fleet

        def run(retriever: ExperienceRetriever) -> list[tuple[Experience, float]]:
            return retriever.index.query(retriever.query_vector(landmarks, body.query), body.k)

        try:
            hits = await asyncio.to_thread(run, await self.retrievers.get(fleet))
        except Exception as exc:  # noqa: BLE001
            raise Unavailable(f"The experience index is unavailable ({type(exc).__name__}: {exc}).") from exc
        if not hits:
            return []
        async with self.db() as db:
            rows = (
                (
                    await db.execute(
                        select(ExperienceRow).where(
                            ExperienceRow.fleet_id == fleet, ExperienceRow.id.in_([e.id for e, _ in hits])
                        )
                    )
                )
                .scalars()
                .all()
            )
        current = {r.id: to_experience(r) for r in rows}
        return [
            SearchHit(experience=current[e.id], similarity=sim)
            for e, sim in hits
            if e.id in current and current[e.id].status == "active"
        ]

    async def export(self, principal: Principal, **filters: str | None) -> AsyncIterator[bytes]:
        """JSON Lines of every matching experience of the caller's fleet, oldest first, read in batches."""
        cursor: str | None = None
        while True:
            async with self.db() as db:
                rows = await repo.page(
                    db, fleet=principal.fleet, limit=EXPORT_BATCH, cursor=cursor, **filters
                )
            if not rows:
                return
            yield "".join(json.dumps(r.body, ensure_ascii=False) + "\n" for r in rows).encode()
            if len(rows) < EXPORT_BATCH:
                return
            cursor = encode_cursor(rows[-1].created_at, rows[-1].id)

    async def import_stream(
        self, chunks: AsyncIterator[bytes], principal: Principal, limits: ImportLimits
    ) -> ImportResult:
        """Apply a JSON Lines body as it arrives, batch by batch (docs/service.md, "Importing"): create unknown
        ids, update those whose incoming version is newer, skip the rest. Every line before a bad one is
        applied and the import stops there; a body past `limits.max_bytes` stops with 413."""
        result = ImportResult(created=0, updated=0, skipped=0)
        reader = LineReader(limits.max_line_bytes)
        seen: set[str] = set()
        pending: list[tuple[int, bytes]] = []
        received = 0

        async def apply(batch: list[tuple[int, bytes]]) -> None:
            exps, error = await self._validate(batch, seen)
            await self._import_batch(exps, principal, limits, result)
            if error is not None:
                raise Invalid(f"{error} {_applied(result)} Fix that line and send the file again.")
            if limits.pause_s > 0:
                await asyncio.sleep(limits.pause_s)

        async for chunk in chunks:
            received += len(chunk)
            if received > limits.max_bytes:
                raise PayloadTooLarge(
                    f"The import body is larger than {limits.max_bytes} bytes (SEVLN_MAX_IMPORT_BYTES). "
                    f"{_applied(result, stopped=True)} Send the rest in another request."
                )
            lines, too_long = reader.feed(chunk)
            pending.extend(lines)
            while len(pending) >= limits.batch or (too_long is not None and pending):
                batch, pending = pending[: limits.batch], pending[limits.batch :]
                await apply(batch)
            if too_long is not None:
                raise Invalid(
                    f"Line {too_long} is longer than {limits.max_line_bytes} bytes. {_applied(result)} "
                    "Fix that line and send the file again."
                )
        pending.extend(reader.close())
        while pending:
            batch, pending = pending[: limits.batch], pending[limits.batch :]
            await apply(batch)
        return result

    async def _validate(
        self, lines: Sequence[tuple[int, bytes]], seen: set[str]
    ) -> tuple[list[Experience], str | None]:
        """`_validate_lines` in pieces of VALIDATE_PIECE from the bulk lane, stopping at the first bad line."""
        exps: list[Experience] = []
        for start in range(0, len(lines), VALIDATE_PIECE):
            piece, error = await self._lane.run(_validate_lines, lines[start : start + VALIDATE_PIECE], seen)
            exps.extend(piece)
            if error is not None:
                return exps, error
        return exps, None

    async def _import_batch(
        self, incoming: Sequence[Experience], principal: Principal, limits: ImportLimits, result: ImportResult
    ) -> None:
        """One batch of an import: decide from a read, embed and index off the write lock, then one short
        write transaction that re-checks each id (a concurrent edit wins over a stale line)."""
        if not incoming:
            return
        fleet = principal.fleet
        async with self.db() as db:
            known = await repo.versions(db, fleet, [e.id for e in incoming])
        todo = [e for e in incoming if e.id not in known or e.version > known[e.id]]
        result.skipped += len(incoming) - len(todo)
        if not todo:
            return
        embedded = await self._embed_in_chunks(todo, limits.embed_chunk)
        written: list[Experience] = []
        creates: list[Experience] = []
        async with self.db.begin() as db:
            existing = await repo.get_many(db, fleet, [e.id for e in todo])
            for exp in todo:
                row = existing.get(exp.id)
                if row is None:
                    creates.append(exp)
                elif exp.version > row.version:
                    self._replace(db, row, exp, actor=principal.actor)
                else:
                    continue
                written.append(exp)
            await repo.insert_many(
                db,
                [_row_values(e, fleet) for e in creates],
                [_history_values(e, principal.actor, fleet) for e in creates],
            )
            await self.mark(db, [e.id for e in written], fleet=fleet)
        result.created += len(creates)
        result.updated += len(written) - len(creates)
        result.skipped += len(todo) - len(written)
        try:
            await self.sync_index(
                [e.id for e in written],
                fleet=fleet,
                written=written,
                embedded=embedded,
                strict=True,
                bulk=True,
            )
        except Unavailable as exc:
            raise Unavailable(
                f"{exc.detail.rstrip('.')}. {_applied(result, stopped=True)} They are saved; the index catches "
                "up with them at the next start or write, and sending the file again finishes the import."
            ) from exc

    async def _embed_in_chunks(self, exps: Sequence[Experience], chunk: int) -> Embedded:
        """Vectors for these experiences, `chunk` at a time, in the embedder's bulk process (nice 19): the kernel
        serves the robots' embedding processes first, and each call is small."""
        pieces = [await self.embed(exps[i : i + chunk], bulk=True) for i in range(0, len(exps), chunk)]
        return Embedded(
            list(exps),
            np.concatenate([p.keys for p in pieces]),
            [v for p in pieces for v in p.lessons],
        )

    def _replace(self, db: AsyncSession, row: ExperienceRow, exp: Experience, *, actor: str) -> None:
        before = dict(row.body)
        _apply(row, exp)
        after = _dump(exp)
        db.add(
            ExperienceHistoryRow(
                fleet_id=row.fleet_id,
                experience_id=exp.id,
                version=exp.version,
                action="imported",
                actor=actor,
                at=utcnow(),
                changes={
                    k: {"from": before.get(k), "to": after[k]} for k in after if before.get(k) != after[k]
                },
                snapshot=after,
            )
        )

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


@dataclass(frozen=True)
class ImportLimits:
    """How an import reads and writes: the most bytes in a body and in one line, lines per SQL transaction,
    texts per embedding call, and a pause between batches (yields to robots)."""

    max_bytes: int
    max_line_bytes: int
    batch: int = 256
    embed_chunk: int = 32
    pause_s: float = 0.0


class LineReader:
    """Splits a byte stream into numbered lines as it arrives (blank lines are counted and dropped), holding at
    most one unfinished line, of at most `max_line_bytes`."""

    def __init__(self, max_line_bytes: int) -> None:
        self.max_line_bytes = max_line_bytes
        self._rest = bytearray()
        self._number = 0

    def feed(self, chunk: bytes) -> tuple[list[tuple[int, bytes]], int | None]:
        """The lines this chunk completes, and the number of a line found longer than the limit (the lines
        returned are those before it; nothing after it is read)."""
        self._rest += chunk
        out: list[tuple[int, bytes]] = []
        start = 0
        while (end := self._rest.find(b"\n", start)) >= 0:
            if end - start > self.max_line_bytes:
                return out, self._number + 1
            self._number += 1
            line = bytes(self._rest[start:end])
            if line.strip():
                out.append((self._number, line))
            start = end + 1
        del self._rest[:start]
        if len(self._rest) > self.max_line_bytes:
            return out, self._number + 1
        return out, None

    def close(self) -> list[tuple[int, bytes]]:
        """The last line, when the body does not end with a newline."""
        rest, self._rest = bytes(self._rest), bytearray()
        if not rest.strip():
            return []
        self._number += 1
        return [(self._number, rest)]


def _validate_lines(
    lines: Sequence[tuple[int, bytes]], seen: set[str]
) -> tuple[list[Experience], str | None]:
    """The experiences of these lines, validated with the public schema, up to the first bad line, and what is
    wrong with that line (None when every line is good). Blocking: run it in a thread."""
    out: list[Experience] = []
    for number, raw in lines:
        try:
            body = ExperienceImport.model_validate_json(raw)
        except ValidationError as exc:
            return out, f"Line {number}: {_line_problem(exc)}"
        if body.id in seen:
            return out, f"Line {number}: experience {body.id} appears twice in the file."
        now = utcnow()
        exp = Experience.model_validate(
            {
                **body.model_dump(exclude={"created_at", "updated_at"}),
                "created_at": body.created_at or now,
                "updated_at": body.updated_at or body.created_at or now,
            }
        )
        seen.add(exp.id)
        out.append(exp)
    return out, None


def _line_problem(exc: ValidationError) -> str:
    errors = list(exc.errors())
    if errors and errors[0].get("type") in ("json_invalid", "json_type", "model_type"):
        return "not a JSON object."
    if errors and not errors[0].get("loc"):  # a rule over the whole line, not one field
        return str(errors[0].get("msg", "is not valid")).removeprefix("Value error, ").rstrip(".") + "."
    return validation_sentence(errors)


def _applied(result: ImportResult, *, stopped: bool = False) -> str:
    done = result.created + result.updated + result.skipped
    where = "before the import stopped" if stopped else "before it"
    return (
        f"The {done} line{'' if done == 1 else 's'} {where} {'was' if done == 1 else 'were'} applied "
        f"(created {result.created}, "
        f"updated {result.updated}, skipped {result.skipped})."
    )


def _row_values(exp: Experience, fleet: str) -> dict[str, Any]:
    return {
        "fleet_id": fleet,
        "id": exp.id,
        "status": exp.status,
        "version": exp.version,
        "instruction": exp.instruction,
        "landmark_tags": repo.landmark_tags(exp.landmarks),
        "environment_id": exp.environment_id,
        "source_session_id": exp.source_session_id,
        "body": _dump(exp),
        "created_at": exp.created_at,
        "updated_at": exp.updated_at,
    }


def _history_values(exp: Experience, actor: str, fleet: str) -> dict[str, Any]:
    body = _dump(exp)
    return {
        "fleet_id": fleet,
        "experience_id": exp.id,
        "version": exp.version,
        "action": "imported",
        "actor": actor,
        "at": utcnow(),
        "changes": {"fields": sorted(body)},
        "snapshot": body,
    }
