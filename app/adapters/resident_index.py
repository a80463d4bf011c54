"""An in-process copy of one lesson collection, searched without a call into Chroma: an HNSW graph (FAISS) over
the records' keys, with their lessons parsed beside it. A step's option-judgment query through Chroma costs about
1 ms a call and 0.5 ms a query vector inside Chroma's runtime whatever the collection holds; here the same search,
built with Chroma's HNSW settings, takes a fraction of that (docs/results.md). Chroma stays the
index of record: this copy is filled from it, follows the writes of its own process at once and other processes'
at the next check (ChromaLessonIndex.sync_resident, RESIDENT_SYNC_S)."""

from __future__ import annotations

import threading
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager

import faiss
import numpy as np

from app.adapters.lesson_records import with_similarity
from app.core.ports import LessonHit

# Chroma's own HNSW settings (hnsw:M, hnsw:construction_ef, hnsw:search_ef), so that what is found is as near as
# a second build of the same graph gets (docs/self-evolution.md, "Where they live").
NEIGHBOURS = 16
CONSTRUCTION_EF = 100
SEARCH_EF = 100
# Past this many records the copy is not made (its keys alone would take more than ~450 MB): queries go to Chroma.
RESIDENT_MAX = 150_000
# Removed records stay in the graph, skipped by every search, until they are this share of it; then the live ones
# are built into a new graph, which holds the index's lock while it runs (~10 s at 44,000 records on 2 cores:
# the steps of that moment wait; a curation or re-reflection of a quarter of the store brings it on).
REBUILD_SHARE = 0.25


@contextmanager
def _one_openmp_thread() -> Iterator[None]:
    """FAISS on one OpenMP thread for the call: a graph that does not depend on threads' timing (a frozen store
    answers alike on every load), and no team of threads woken for a step's few vectors. FAISS shares torch's
    OpenMP runtime and the setting is the calling thread's own, so it is put back after."""
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


class ResidentIndex:
    """Records (id, unit key, lesson hit) of one collection in an inner-product HNSW; thread-safe. Similarities are
    cosines, as Chroma's cosine space gives them (1 - distance)."""

    def __init__(self, dimension: int) -> None:
        self.dimension = dimension
        self._lock = threading.Lock()
        self._graph = self._new_graph()
        self._ids: list[str] = []  # by label (FAISS numbers records in the order they were added)
        self._hits: list[LessonHit | None] = []  # None: removed
        self._label: dict[str, int] = {}  # live records only
        self._by_experience: dict[str, set[int]] = {}  # live labels by experience id
        self._live_bits: np.ndarray | None = None  # the bitmap searches skip removed labels by, when any are
        self.ready = False  # every record of the collection is in (until then, ask Chroma)

    def _new_graph(self) -> faiss.IndexHNSWFlat:
        graph = faiss.IndexHNSWFlat(self.dimension, NEIGHBOURS, faiss.METRIC_INNER_PRODUCT)
        graph.hnsw.efConstruction = CONSTRUCTION_EF
        graph.hnsw.efSearch = SEARCH_EF
        return graph

    def __len__(self) -> int:
        return len(self._label)

    def ids(self) -> set[str]:
        with self._lock:
            return set(self._label)

    def add(self, ids: Sequence[str], keys: np.ndarray, hits: Sequence[LessonHit]) -> int:
        """Add the records not held already (an id stands for one record's content); returns how many."""
        with self._lock:
            return self._add(ids, keys, hits)

    def _add(self, ids: Sequence[str], keys: np.ndarray, hits: Sequence[LessonHit]) -> int:
        fresh = [i for i, rid in enumerate(ids) if rid not in self._label]
        fresh = list({ids[i]: i for i in fresh}.values())  # an id twice in one call: once
        if not fresh:
            return 0
        vectors = np.ascontiguousarray(np.asarray(keys, dtype=np.float32)[fresh])
        if vectors.shape[1] != self.dimension:
            raise ValueError(f"keys are {vectors.shape[1]} wide; this index holds {self.dimension}")
        start = len(self._ids)
        with _one_openmp_thread():
            self._graph.add(vectors)
        for n, i in enumerate(fresh):
            label = start + n
            self._ids.append(ids[i])
            self._hits.append(hits[i])
            self._label[ids[i]] = label
            self._by_experience.setdefault(hits[i].experience_id, set()).add(label)
        self._live_bits = None  # rebuilt at the next search, with the new labels live
        return len(fresh)

    def remove_experiences(self, experience_ids: Iterable[str]) -> int:
        """Remove every record of these experiences; returns how many."""
        with self._lock:
            return self._remove(
                [label for eid in experience_ids for label in self._by_experience.get(eid, ())]
            )

    def remove_ids(self, ids: Iterable[str]) -> int:
        with self._lock:
            return self._remove([self._label[rid] for rid in ids if rid in self._label])

    def _remove(self, labels: list[int]) -> int:
        removed = 0
        for label in labels:
            hit = self._hits[label]
            if hit is None:
                continue
            self._label.pop(self._ids[label], None)
            self._hits[label] = None
            held = self._by_experience[hit.experience_id]
            held.discard(label)
            if not held:
                del self._by_experience[hit.experience_id]
            removed += 1
        if removed:
            self._live_bits = None
            if len(self._ids) - len(self._label) > REBUILD_SHARE * len(self._ids):
                self._rebuild()
        return removed

    def _rebuild(self) -> None:
        """A new graph of the live records only (their keys read back from the old one)."""
        live = sorted(self._label.values())
        keys = self._graph.reconstruct_n(0, len(self._ids))[live] if live else np.zeros((0, self.dimension))
        ids = [self._ids[label] for label in live]
        hits = [hit for label in live if (hit := self._hits[label]) is not None]
        self._graph = self._new_graph()
        self._ids, self._hits, self._label, self._by_experience = [], [], {}, {}
        self._add(ids, keys, hits)

    def search(self, queries: np.ndarray, k: int) -> list[list[LessonHit]]:
        """For each query, the k nearest live records' hits with their cosine, best first."""
        queries = np.ascontiguousarray(np.asarray(queries, dtype=np.float32).reshape(-1, self.dimension))
        if k <= 0 or len(queries) == 0:
            return [[] for _ in range(len(queries))]
        with self._lock:
            total = len(self._ids)
            if not self._label:
                return [[] for _ in range(len(queries))]
            params = faiss.SearchParametersHNSW()
            params.efSearch = max(SEARCH_EF, k)
            if len(self._label) < total:
                if self._live_bits is None:
                    live = np.zeros(total, dtype=bool)
                    live[list(self._label.values())] = True
                    self._live_bits = np.packbits(live, bitorder="little")
                # The selector reads the bitmap in place: `bits` keeps it alive through the search.
                bits = self._live_bits
                params.sel = faiss.IDSelectorBitmap(total, faiss.swig_ptr(bits))
            with _one_openmp_thread():
                sims, labels = self._graph.search(queries, min(k, len(self._label)), params=params)
            return [
                [
                    with_similarity(hit, float(sim))
                    for sim, label in zip(row_sims, row_labels, strict=True)
                    if label >= 0 and (hit := self._hits[label]) is not None
                ]
                for row_sims, row_labels in zip(sims, labels, strict=True)
            ]
