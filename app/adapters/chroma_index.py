"""Chroma-backed ExperienceIndex: our own embeddings (never Chroma's default ONNX model), cosine space.

The collection is named after the embedding model so a model change never mixes vectors. Each record carries the
experience JSON (its retrieval view) in its metadata (`body`, compressed: app/adapters/record_body.py), so a query
returns whole experiences; not as its document, which Chroma's local store full-text indexes at a cost no query
here uses (a record written before keeps it there and is read from there). Only `active` experiences are kept
in the collection: a quarantined or archived one is removed from it (SQL keeps it), so queries need no metadata
filter, which in Chroma turns the HNSW search into a scan (368 ms instead of ~2 ms at 100k records, measured by
`sevln bench perf`).
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from app.adapters.embedder import collection_safe
from app.adapters.record_body import BODY_KEY, pack_body, stored_body
from app.core.experience import Experience
from app.core.fleet import DEFAULT_FLEET
from app.core.ports import StoreUnavailable

COLLECTION_PREFIX = "sevln-exp-"
# How many records Chroma's HNSW index takes before it persists them. Until then its local writer reads back every
# record not yet persisted on each write: at Chroma's default (1,000) a one-record write into a few thousand records
# costs more than twice what it does at 100 (docs/results.md, docs/history/); persisting 100 records at a time is
# incremental, so the bulk load is no slower.
SYNC_THRESHOLD = 100
# Hex characters of the fleet id's SHA-256 in a non-default fleet's collection names (fleet_collection).
FLEET_TAG_CHARS = 16

log = logging.getLogger(__name__)


def collection_name(model_name: str, fleet: str = DEFAULT_FLEET) -> str:
    """The collection for vectors of `model_name` in `fleet` (3–63 chars, as Chroma requires)."""
    return fleet_collection(f"{COLLECTION_PREFIX}{collection_safe(model_name)}", fleet)


def fleet_tag(fleet: str) -> str:
    """What a non-default fleet's collection names end in: 16 hex of the SHA-256 of its id (64 bits)."""
    return hashlib.sha256(fleet.encode()).hexdigest()[:FLEET_TAG_CHARS]


def fleet_collection(name: str, fleet: str) -> str:
    """`name` for the default fleet (the collections from before fleets), `name--<fleet_tag>` for the others: each
    fleet searches only its own collections, with no metadata filter (which would turn HNSW into a scan). The tag
    has a fixed length, so no cut of `name` can make two fleets meet in one collection."""
    if fleet == DEFAULT_FLEET:
        return name[:63]
    return f"{name[: 63 - 2 - FLEET_TAG_CHARS]}--{fleet_tag(fleet)}"


def legacy_fleet_collection(name: str, fleet: str) -> str:
    """The name a fleet's collection had before `fleet_collection` hashed the fleet id: `name--fleet`, `name` cut
    to fit, so that two fleet ids could meet in one (opening a fleet's collections renames these)."""
    if fleet == DEFAULT_FLEET:
        return name[:63]
    return f"{name[: 63 - len(fleet) - 2]}--{fleet}"


def open_collection(
    client: Any,
    name: str,
    *,
    space: str,
    metadata: dict[str, Any],
    fleet: str = DEFAULT_FLEET,
    legacy: str | None = None,
) -> Any:
    """Open (or create) the collection `name` of `fleet`: our own vectors in `space`, persisted every
    SYNC_THRESHOLD records, the fleet recorded in its metadata. When `name` does not exist but `legacy` (its name
    before) does, that one is renamed to `name` first, records and all. A collection made before with another
    threshold is changed to it, which Chroma applies from the next time a process opens the store."""
    if legacy is not None and legacy != name:
        adopt_legacy(client, name, legacy, fleet)
    collection = client.get_or_create_collection(
        name,
        embedding_function=None,
        configuration={"hnsw": {"space": space, "sync_threshold": SYNC_THRESHOLD}},
        metadata={**metadata, "fleet": fleet},
    )
    hnsw = (getattr(collection, "configuration_json", None) or {}).get("hnsw") or {}
    if hnsw.get("sync_threshold") != SYNC_THRESHOLD:
        try:
            collection.modify(configuration={"hnsw": {"sync_threshold": SYNC_THRESHOLD}})
        except Exception:  # noqa: BLE001 - a store that keeps its threshold still works, only writes slower
            log.warning("could not set %s's sync threshold to %d", name, SYNC_THRESHOLD, exc_info=True)
    return collection


def adopt_legacy(client: Any, name: str, legacy: str, fleet: str) -> None:
    """Rename the collection `legacy` to `name` when `name` does not exist yet, unless its metadata says it
    belongs to another fleet; the fleet id is then recorded in its metadata."""
    from chromadb.errors import NotFoundError

    try:
        client.get_collection(name, embedding_function=None)
        return  # already there: nothing to migrate
    except NotFoundError:
        pass
    try:
        old = client.get_collection(legacy, embedding_function=None)
    except NotFoundError:
        return
    owner = (old.metadata or {}).get("fleet")
    if owner is not None and owner != fleet:
        log.warning("collection %s belongs to fleet %s, not %s: left as it is", legacy, owner, fleet)
        return
    old.modify(name=name)
    log.info("renamed fleet %s's collection %s to %s", fleet, legacy, name)
    if len(legacy) == 63:  # cut to fit: another fleet id may have been cut to the same name and shared it
        log.warning(
            "%s was cut to Chroma's 63 characters, so another fleet may have written into it too; "
            "`sevln reindex` rebuilds every fleet's index from SQL",
            legacy,
        )
    try:
        renamed = client.get_collection(name, embedding_function=None)
        renamed.modify(metadata={**(renamed.metadata or {}), "fleet": fleet})
    except Exception:  # noqa: BLE001 - the name is what keeps fleets apart; the metadata only records it
        log.warning("could not record fleet %s in %s's metadata", fleet, name, exc_info=True)


@contextmanager
def reachable() -> Iterator[None]:
    """Turn a Chroma server that cannot be reached (refused, reset, timed out) into StoreUnavailable."""
    import httpx

    try:
        yield
    except (httpx.TransportError, ConnectionError) as exc:
        raise StoreUnavailable(f"the Chroma server cannot be reached ({type(exc).__name__}: {exc})") from exc


def make_client(*, path: Path | None = None, url: str | None = None) -> Any:
    """A PersistentClient under `path`, or an HttpClient for a `chroma run` server at `url`."""
    import chromadb
    from chromadb.config import Settings as ChromaSettings

    chroma_settings = ChromaSettings(anonymized_telemetry=False, allow_reset=False)
    if url:
        parsed = urlparse(url)
        return chromadb.HttpClient(
            host=parsed.hostname or "127.0.0.1",
            port=parsed.port or (443 if parsed.scheme == "https" else 8000),
            ssl=parsed.scheme == "https",
            settings=chroma_settings,
        )
    if path is None:
        raise ValueError("a Chroma path or URL is required")
    path.mkdir(parents=True, exist_ok=True)
    return chromadb.PersistentClient(path=str(path), settings=chroma_settings)


class ChromaExperienceIndex:
    """ExperienceIndex over one Chroma collection. Methods are blocking: call them from a worker thread."""

    def __init__(self, client: Any, *, model_name: str, dimension: int, fleet: str = DEFAULT_FLEET) -> None:
        self.client = client
        # Chroma refuses a write larger than its max batch (5,461 rows for the local client): write in chunks.
        # Asked once: for a `chroma run` server the answer is a round trip.
        self._batch = max(int(getattr(client, "get_max_batch_size", lambda: 5000)()), 1)
        self.name = collection_name(model_name, fleet)
        self.fleet = fleet
        self._legacy = legacy_fleet_collection(collection_name(model_name), fleet)
        # As recorded before fleets: the model part of the default fleet's (63-character) name.
        self.model_name = collection_name(model_name)[len(COLLECTION_PREFIX) :]
        self.dimension = dimension
        self._lock = threading.Lock()
        self._collection = self._open()

    def _open(self) -> Any:
        return open_collection(
            self.client,
            self.name,
            space="cosine",
            metadata={"embedding_model": self.model_name, "dimension": self.dimension},
            fleet=self.fleet,
            legacy=self._legacy,
        )

    def upsert(self, experiences: Sequence[Experience], vectors: np.ndarray) -> None:
        if not experiences:
            return
        vecs = np.asarray(vectors, dtype=np.float32)
        if vecs.shape != (len(experiences), self.dimension):
            raise ValueError(
                f"expected {len(experiences)} vectors of dimension {self.dimension}, got {vecs.shape}"
            )
        keep = [i for i, e in enumerate(experiences) if e.status == "active"]
        drop = [e.id for e in experiences if e.status != "active"]
        batch = self._batch
        with self._lock, reachable():
            for start in range(0, len(keep), batch):
                rows = keep[start : start + batch]
                self._collection.upsert(
                    ids=[experiences[i].id for i in rows],
                    embeddings=vecs[rows],
                    metadatas=[
                        {**_metadata(experiences[i]), BODY_KEY: pack_body(experiences[i].model_dump_json())}
                        for i in rows
                    ],
                )
            for start in range(0, len(drop), batch):
                self._collection.delete(ids=drop[start : start + batch])

    def query(self, vector: np.ndarray, k: int) -> list[tuple[Experience, float]]:
        if k <= 0:
            return []
        query = np.asarray(vector, dtype=np.float32).reshape(1, -1)
        with self._lock, reachable():
            result = self._collection.query(
                query_embeddings=query,
                n_results=k,
                include=["metadatas", "documents", "distances"],
            )
        metas = (result.get("metadatas") or [[]])[0]
        docs = (result.get("documents") or [[]])[0]
        dists = (result.get("distances") or [[]])[0]
        return [
            (Experience.model_validate_json(body), 1.0 - float(dist))
            for meta, doc, dist in zip(metas, docs, dists, strict=True)
            if (body := stored_body(meta, doc)) is not None
        ]

    def delete(self, ids: Sequence[str]) -> None:
        if not ids:
            return
        with self._lock, reachable():
            self._collection.delete(ids=list(ids))

    def count(self) -> int:
        with self._lock, reachable():
            return int(self._collection.count())

    def ids(self) -> list[str]:
        """Every id in the collection (the active experiences)."""
        with self._lock, reachable():
            return list(self._collection.get(include=[])["ids"])

    def versions(self) -> dict[str, int]:
        """Every entry's experience version, by id (for `sevln reindex --check`)."""
        with self._lock, reachable():
            got = self._collection.get(include=["metadatas"])
        return {
            i: int((m or {}).get("version", 0))
            for i, m in zip(got["ids"], got["metadatas"] or [], strict=True)
        }

    def clear(self) -> None:
        """Drop and recreate the collection (for a full reindex)."""
        with self._lock, reachable():
            self.client.delete_collection(self.name)
            self._collection = self._open()


def _metadata(exp: Experience) -> dict[str, str | int]:
    meta: dict[str, str | int] = {"status": exp.status, "version": exp.version}
    if exp.environment_id:
        meta["environment_id"] = exp.environment_id
    if exp.source_session_id:
        meta["source_session_id"] = exp.source_session_id
    return meta
