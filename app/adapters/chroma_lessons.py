"""Chroma-backed LessonIndex: one collection per lesson kind, keyed by each lesson's key embedding (its goal's;
for an option judgment, its goal's and its option's side by side, twice as wide).

Kinds get their own collections (`sevln-lessons-move-<model>`, `sevln-lessons-stop-<model>`,
`sevln-lessons-option-<model>`, `sevln-lessons-stop_state-<model>`) because a metadata filter turns Chroma's HNSW
search into a scan, and their keys differ in width; the store holds tens of lessons per experience, so these
collections are the large ones. A record's body is the lesson's JSON (a few hundred bytes: a vector store's
write cost grows with what it holds), kept in its metadata (`body`), not its document: Chroma's local store
full-text indexes every document, which no query here reads, and that costs an add more than the same string as
metadata (docs/self-evolution.md, "Where they live"); the stop-state judgments, never searched by vector, are an experience's
judgments together in few records (app/adapters/lesson_records.py). A record's metadata says which experience it
belongs to, so an experience's lessons are replaced or removed together. Only lessons of `active` experiences are
indexed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from cachetools import LRUCache

from app.adapters.chroma_index import fleet_collection, legacy_fleet_collection, open_collection, reachable
from app.adapters.embedder import collection_safe
from app.adapters.lesson_records import (
    EUCLIDEAN_KINDS,
    KINDS,
    WHOLE_KINDS,
    hit_of,
    hits_of,
    key_dimension,
    lesson_entries,
    lesson_records,
    lessons_in,
    refuse_whole_kind,
    with_similarity,
)
from app.adapters.record_body import BODY_KEY, pack_body, stored_body
from app.adapters.resident_index import RESIDENT_MAX, ResidentIndex
from app.core.experience import Experience
from app.core.fleet import DEFAULT_FLEET
from app.core.lessons import LessonKind
from app.core.ports import LessonHit, LessonVectors

COLLECTION_PREFIX = "sevln-lessons-"
# Lessons kept in memory once fetched, the ones steps keep asking for: ~1 kB each, a move lesson ~4 kB with its
# look vectors (about 80 MB when full, in a fill's mix of kinds).
FETCHED_RECORDS = 50_000
# The kind a step searches (its option judgments): where a process warms it, a copy of it lives in the process
# (app/adapters/resident_index.py), filled RESIDENT_PAGE records at a time and checked against Chroma, for what
# other processes wrote, at most every RESIDENT_SYNC_S seconds (as long as a session's lessons are remembered).
RESIDENT_KIND: LessonKind = "option"
RESIDENT_PAGE = 1000
RESIDENT_SYNC_S = 30.0

log = logging.getLogger(__name__)


def lesson_collection_name(kind: LessonKind, model_name: str, fleet: str = DEFAULT_FLEET) -> str:
    """The collection of `kind` lessons keyed by vectors of `model_name` in `fleet` (3–63 chars)."""
    return fleet_collection(f"{COLLECTION_PREFIX}{kind}-{collection_safe(model_name)}", fleet)


class ChromaLessonIndex:
    """LessonIndex over one Chroma collection per kind. Methods are blocking: call them from a worker thread."""

    def __init__(self, client: Any, *, model_name: str, dimension: int, fleet: str = DEFAULT_FLEET) -> None:
        self.client = client
        self.model_name = model_name
        self.fleet = fleet
        self.dimension = dimension
        self._lock = threading.Lock()
        self._collections = {kind: self._open(kind) for kind in KINDS}
        self._batch = int(getattr(client, "get_max_batch_size", lambda: 5000)())
        # The records already fetched, parsed, by id; bounded, the least recently used dropped first.
        self._fetched: LRUCache[str, LessonHit] = LRUCache(maxsize=FETCHED_RECORDS)
        # How many lessons each record of a whole-read kind holds, by id (an id stands for one record's content).
        self._held: dict[str, int] = {}
        # The in-process copy of RESIDENT_KIND, once `warm` made it; queries use it when it is `ready`.
        self._resident: ResidentIndex | None = None
        self._synced_at = 0.0
        self._syncing = False

    def _open(self, kind: LessonKind) -> Any:
        return open_collection(
            self.client,
            lesson_collection_name(kind, self.model_name, self.fleet),
            space="l2" if kind in EUCLIDEAN_KINDS else "cosine",
            metadata={
                "embedding_model": self.model_name,
                "dimension": key_dimension(kind, self.dimension),
                "kind": kind,
            },
            fleet=self.fleet,
            legacy=legacy_fleet_collection(lesson_collection_name(kind, self.model_name), self.fleet),
        )

    def upsert(
        self, experiences: Sequence[Experience], vectors: LessonVectors, *, fresh: bool = False
    ) -> None:
        """Delete the experiences' lessons by experience id, then add the new ones; `fresh` skips the deletes (a
        Chroma call per kind, 2–7 ms each at 100k lessons: about a quarter of a reflection's write). Adding an id that
        is there already is ignored by Chroma, and an id stands for one record (`record_id`)."""
        if not experiences:
            return
        records = lesson_records(experiences, vectors, self.dimension)
        ids = [e.id for e in experiences]
        with self._lock, reachable():
            for kind, collection in self._collections.items():
                if not fresh:
                    collection.delete(where={"experience_id": {"$in": ids}})
                rows = records[kind]
                for start in range(0, len(rows), self._batch):
                    chunk = rows[start : start + self._batch]
                    collection.add(
                        ids=[r[0] for r in chunk],
                        embeddings=np.asarray([r[2] for r in chunk], dtype=np.float32),
                        metadatas=[{**r[3], BODY_KEY: pack_body(r[1])} for r in chunk],  # type: ignore[misc]
                    )
            resident = self._resident
            if resident is not None:  # this process's own writes show in its copy at once
                if not fresh:
                    resident.remove_experiences(ids)
                rows = records[RESIDENT_KIND]
                if rows:
                    resident.add(
                        [r[0] for r in rows],
                        np.asarray([r[2] for r in rows], dtype=np.float32),
                        [hit_of(r[1], dict(r[3]), 0.0) for r in rows],
                    )

    def query(self, vectors: np.ndarray, k: int, kind: LessonKind) -> list[list[LessonHit]]:
        """Ask Chroma for ids and distances only, and fetch the lessons of ids not seen before: fetching
        documents and metadata is most of a query's cost, and a session's steps ask for many of the same
        judgments (in closed loop this halves the policy's per-step time; docs/benchmarks.md). A record's id
        stands for one lesson (`record_id`), so what was fetched stays right."""
        refuse_whole_kind(kind)
        queries = np.asarray(vectors, dtype=np.float32).reshape(-1, key_dimension(kind, self.dimension))
        if k <= 0 or len(queries) == 0:
            return [[] for _ in range(len(queries))]
        resident = self._resident if kind == RESIDENT_KIND else None
        if resident is not None and resident.ready:  # no call into Chroma, and no wait on its lock
            self._sync_soon()
            return resident.search(queries, k)
        collection = self._collections[kind]
        with self._lock, reachable():  # an empty collection answers empty lists (no count() round trip)
            result = collection.query(query_embeddings=queries, n_results=k, include=["distances"])
            ids: list[list[str]] = [list(row) for row in result.get("ids") or []]
            known: dict[str, LessonHit] = {}
            missing: list[str] = []
            for rid in dict.fromkeys(i for row in ids for i in row):  # each id looked up once
                hit = self._fetched.get(rid)
                if hit is None:
                    missing.append(rid)
                else:
                    known[rid] = hit
            missing.sort()
            if missing:
                got = collection.get(ids=missing, include=["metadatas"])
                old: list[str] = []  # records written before bodies moved to the metadata: their document
                for rid, meta in zip(got["ids"], got.get("metadatas") or [], strict=True):
                    body = stored_body(meta, None)
                    if body is None:
                        old.append(rid)
                    else:
                        known[rid] = self._fetched[rid] = hit_of(body, dict(meta or {}), 0.0)
                if old:
                    got = collection.get(ids=old, include=["documents", "metadatas"])
                    for rid, doc, meta in zip(
                        got["ids"], got.get("documents") or [], got.get("metadatas") or [], strict=True
                    ):
                        if doc is not None:
                            known[rid] = self._fetched[rid] = hit_of(doc, dict(meta or {}), 0.0)
        return [
            [
                with_similarity(known[rid], 1.0 - float(dist))
                for rid, dist in zip(row, dists, strict=True)
                if rid in known
            ]
            for row, dists in zip(ids, result.get("distances") or [], strict=True)
        ]

    def warm(self, kind: LessonKind = "option", limit: int = FETCHED_RECORDS) -> int:
        """Keep up to `limit` records of `kind` fetched, so that a step's query finds their lessons without a
        second round trip (which was ~3 of a step's ~7 ms for its option judgments on a 100k-lesson store):
        the service warms the option judgments when it opens a store, in the background (~2 s for 45,000).
        Page by page, so queries go on meanwhile. Returns how many records it read. Blocking.

        RESIDENT_KIND's records, up to RESIDENT_MAX, are instead copied into the process (`ResidentIndex`), so
        that a step's option judgments are searched without a call into Chroma (~1 ms a call whatever the
        collection holds, plus ~0.5 ms a query vector; docs/results.md)."""
        refuse_whole_kind(kind)
        if kind == RESIDENT_KIND:
            with self._lock, reachable():
                count = int(self._collections[kind].count())
            if count <= RESIDENT_MAX:
                return self._copy_resident()
            log.info("%d %s records: more than an in-process copy holds; steps ask Chroma", count, kind)
        read = 0
        while read < limit:
            page = min(self._batch, limit - read)
            with self._lock, reachable():
                got = self._collections[kind].get(include=["documents", "metadatas"], limit=page, offset=read)
                for rid, doc, meta in zip(
                    got["ids"], got.get("documents") or [], got.get("metadatas") or [], strict=True
                ):
                    body = stored_body(meta, doc)
                    if body is not None and rid not in self._fetched:
                        self._fetched[rid] = hit_of(body, dict(meta or {}), 0.0)
            read += len(got["ids"])
            if len(got["ids"]) < page:
                break
        return read

    def _copy_resident(self) -> int:
        """Fill a new in-process copy of RESIDENT_KIND page by page (the records' keys, parsed lessons), then
        bring it level with Chroma (`sync_resident`: what paging by offset missed while others wrote) and use it.
        Until then queries ask Chroma; this process's writes go to the copy from the start."""
        resident = ResidentIndex(key_dimension(RESIDENT_KIND, self.dimension))
        with self._lock:
            self._resident = resident
        read = 0
        try:
            while True:
                with self._lock, reachable():
                    got = self._collections[RESIDENT_KIND].get(
                        include=["embeddings", "documents", "metadatas"], limit=RESIDENT_PAGE, offset=read
                    )
                resident.add(*_resident_rows(got))  # outside the lock: steps' Chroma queries go on
                read += len(got["ids"])
                if len(got["ids"]) < RESIDENT_PAGE:
                    break
            self.sync_resident()
        except BaseException:  # a copy left half made would only grow: steps go on asking Chroma
            with self._lock:
                if self._resident is resident:
                    self._resident = None
            raise
        resident.ready = True
        return read

    def sync_resident(self) -> None:
        """Make the in-process copy hold what Chroma holds: drop the records Chroma no longer has, fetch the ones
        it lacks (another process's writes). Lists the collection's ids under the lock, which takes a
        while for a large collection (about a tenth of a second at 44,000 records). Blocking."""
        resident = self._resident
        if resident is None:
            return
        with self._lock, reachable():
            collection = self._collections[RESIDENT_KIND]
            held = set(collection.get(include=[])["ids"])
            have = resident.ids()
            resident.remove_ids(have - held)
            missing = sorted(held - have)
            for start in range(0, len(missing), RESIDENT_PAGE):
                got = collection.get(
                    ids=missing[start : start + RESIDENT_PAGE],
                    include=["embeddings", "documents", "metadatas"],
                )
                resident.add(*_resident_rows(got))
            self._synced_at = time.monotonic()

    def _sync_soon(self) -> None:
        """Past RESIDENT_SYNC_S since the copy was last checked, check it in a thread of its own (one at a time):
        the step that notices does not wait."""
        if self._syncing or time.monotonic() - self._synced_at < RESIDENT_SYNC_S:
            return
        self._syncing = True

        def run() -> None:
            try:
                self.sync_resident()
            except Exception:  # noqa: BLE001 - a store unreachable for a while: the copy is checked again later
                log.warning("checking the in-process option judgments against Chroma failed", exc_info=True)
                self._synced_at = time.monotonic()
            finally:
                self._syncing = False

        threading.Thread(target=run, name="sevln-resident-sync", daemon=True).start()

    def delete(self, experience_ids: Sequence[str]) -> None:
        if not experience_ids:
            return
        with self._lock, reachable():
            for collection in self._collections.values():
                collection.delete(where={"experience_id": {"$in": list(experience_ids)}})
            if self._resident is not None:
                self._resident.remove_experiences(experience_ids)

    def count(self) -> int:
        return sum(self.kind_count(kind) for kind in KINDS)

    def kind_count(self, kind: LessonKind) -> int:
        """A searched kind's record count; a whole-read kind's lessons: its ids, and the lesson count of each id
        not seen before (ids only, then the metadata of new ones: a few ms at 10,000 records)."""
        with self._lock, reachable():
            collection = self._collections[kind]
            if kind not in WHOLE_KINDS:
                return int(collection.count())
            ids = list(collection.get(include=[])["ids"])
            new = [i for i in ids if i not in self._held]
            for start in range(0, len(new), self._batch):
                got = collection.get(ids=new[start : start + self._batch], include=["metadatas"])
                for rid, meta in zip(got["ids"], got.get("metadatas") or [], strict=True):
                    self._held[rid] = lessons_in(dict(meta or {}))
            self._held = {i: self._held[i] for i in ids if i in self._held}
            return sum(self._held.values())

    def lessons_of(self, kind: LessonKind) -> list[LessonHit]:
        """Page through the kind's collection (documents and metadata, no embeddings), every lesson of every
        record."""
        out: list[LessonHit] = []
        collection = self._collections[kind]
        offset = 0
        with self._lock, reachable():
            while True:
                got = collection.get(include=["documents", "metadatas"], limit=self._batch, offset=offset)
                offset += len(got["ids"])
                docs, metas = got.get("documents") or [], got.get("metadatas") or []
                out += [
                    hit
                    for doc, meta in zip(docs, metas, strict=True)
                    if (body := stored_body(meta, doc)) is not None
                    for hit in hits_of(body, dict(meta or {}))
                ]
                if len(got["ids"]) < self._batch:
                    return out

    def entries(self) -> dict[str, tuple[int, int]]:
        """(lessons, experience version) by experience id, over all kinds (for `sevln reindex --check`)."""
        metas: list[dict[str, Any] | None] = []
        kinds: list[LessonKind] = []
        with self._lock, reachable():
            for kind, collection in self._collections.items():
                got = list(collection.get(include=["metadatas"])["metadatas"] or [])
                metas += got
                kinds += [kind] * len(got)
        return lesson_entries(metas, kinds)

    def clear(self) -> None:
        """Drop and recreate the collections (for a full reindex)."""
        with self._lock, reachable():
            for kind in KINDS:
                self.client.delete_collection(lesson_collection_name(kind, self.model_name, self.fleet))
            self._collections = {kind: self._open(kind) for kind in KINDS}
            self._fetched.clear()  # a reindex may write the same lessons with more (their look vectors)
            self._held.clear()
            if self._resident is not None:  # the collection is empty now, and so is its copy
                self._resident = ResidentIndex(key_dimension(RESIDENT_KIND, self.dimension))
                self._resident.ready = True


def _resident_rows(got: dict[str, Any]) -> tuple[list[str], np.ndarray, list[LessonHit]]:
    """(ids, keys, hits) of the records of a Chroma get with embeddings, documents and metadata that hold a
    lesson."""
    ids: list[str] = []
    keys: list[np.ndarray] = []
    hits: list[LessonHit] = []
    embeddings = got.get("embeddings")
    docs = got.get("documents") or [None] * len(got["ids"])
    metas = got.get("metadatas") or [None] * len(got["ids"])
    for rid, key, doc, meta in zip(
        got["ids"], embeddings if embeddings is not None else [], docs, metas, strict=True
    ):
        body = stored_body(meta, doc)
        if body is not None:
            ids.append(rid)
            keys.append(np.asarray(key, dtype=np.float32))
            hits.append(hit_of(body, dict(meta or {}), 0.0))
    return ids, np.asarray(keys, dtype=np.float32) if keys else np.zeros((0, 0), dtype=np.float32), hits
