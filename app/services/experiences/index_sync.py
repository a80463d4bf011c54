"""Record first, index second (docs/service.md): the vector indexes follow SQL through outbox marks, written in a
caller's transaction and handled by a sync after it commits. Every experience service job builds on this class."""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.agent import NavigationAgent
from app.core.experience import Experience
from app.core.fleet import DEFAULT_FLEET
from app.core.retrieval import ExperienceRetriever, FleetRetrievers
from app.db.engine import Database
from app.services.bulk_lane import BulkLane
from app.services.errors import Unavailable
from app.services.experiences import repository as repo
from app.services.experiences.rows import to_experience
from app.services.fleets.quotas import FleetQuotaCheck

INDEX_PIECE = 64  # experiences per index write (far under Chroma's max batch; a short hold of its lock)
# An import's index write: Chroma's upsert holds the GIL throughout (~17 ms for 8 experiences), so keep it short.
BULK_INDEX_PIECE = 8
SYNC_BATCH = 500  # outbox marks handled per round of a sync
log = logging.getLogger(__name__)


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


class IndexSync:
    """Embed experiences, write them to (or delete them from) a fleet's vector indexes, and bring the indexes in
    line with SQL for the experiences marked in the outbox."""

    def __init__(
        self,
        *,
        db: Database,
        retrievers: FleetRetrievers,
        agent: NavigationAgent,
        quotas: FleetQuotaCheck | None = None,
    ) -> None:
        self.db = db
        self.quotas = quotas  # SEVLN_QUOTA_EXPERIENCES for creates and imports (None: no quota)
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
