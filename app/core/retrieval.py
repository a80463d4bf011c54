"""ExperienceRetriever: q = SBERT(l_1 ‖ … ‖ l_m), cosine top-N over the experience index; and the lessons whose
goals read like the sub-instructions of an instruction, from the lesson index."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from app.core.episode import Exclusion
from app.core.experience import Experience, landmark_query_text
from app.core.fleet import DEFAULT_FLEET
from app.core.lessons import LessonKind
from app.core.ports import Embedder, ExperienceIndex, LessonHit, LessonIndex
from app.core.stopping import StopModel, state_key

log = logging.getLogger(__name__)
MAX_SHOTS = 10
# Similarities closer than this are a tie (float noise between batchings of the same text), broken by creation
# time, then id: the same store answers the same query the same way in every process, and two stores that
# grew in the same order (a run over HTTP and its in-process twin, whose ids differ) pick the same experience.
TIE_DECIMALS = 5
# Lesson queries are remembered per goal texts: an episode asks for the same ones at every step, and many
# episodes share sub-instructions ("turn left", "go up the stairs"). A change to the index through this
# retriever forgets them at once: all of them when lessons may have been removed or changed, only those a new
# lesson would enter when experiences are new (a reflection's, an import's); changes made by another process are
# seen within LESSON_CACHE_TTL_S.
LESSON_CACHE_SIZE = 4096
LESSON_CACHE_TTL_S = 30.0
OVERFETCH = 8
BEATEN_CHECK_MAX = 512
# The index's similarities and ours differ by float noise (Chroma computes 1 - distance in float32): a new lesson
# this close to a remembered query's last lesson counts as entering it.
BEATEN_TOLERANCE = 1e-4
REMEMBERED_KINDS = ("move", "stop")
# Stop models (app/core/stopping.py) kept, one per excluded building (a test-time protocol excludes per session),
# how long one is trusted once the judgments have changed by less than a quarter, and the growth that refits it.
STOP_MODELS_KEPT = 64
STOP_MODEL_TTL_S = 300.0
STOP_MODEL_REFIT_GROWTH = 1.25
# How long a read of the stop-state judgments' count is trusted while this retriever changes nothing: a count is
# an index call at almost every step (6 ms p50 at 30k judgments in Chroma); a change through this retriever is
# seen at once, one made by another process (the worker's reflections) within this, as for remembered queries.
STOP_COUNT_TTL_S = LESSON_CACHE_TTL_S


@dataclass(frozen=True)
class _FittedStopModel:
    """A stop model (None: too few judgments), with the judgment count and the time it was fitted at."""

    model: StopModel | None
    count: int
    at: float

    def stale(self, count: int, now: float) -> bool:
        if count == self.count:
            return False
        grown = count >= self.count * STOP_MODEL_REFIT_GROWTH or count * STOP_MODEL_REFIT_GROWTH <= self.count
        return grown or now - self.at >= STOP_MODEL_TTL_S


@dataclass(frozen=True)
class _Remembered:
    """A remembered lesson query: when it was asked, its answer, and what a new lesson must beat to change it
    (per goal: the similarity of the last lesson the index returned, or -inf when it returned fewer than asked)."""

    at: float
    result: list[list[LessonHit]]
    kind: LessonKind
    vectors: np.ndarray
    floors: np.ndarray


class ExperienceRetriever:
    """Embeds landmark strings and asks the index for the N most similar active experiences; finds lessons."""

    def __init__(
        self, embedder: Embedder, index: ExperienceIndex, lessons: LessonIndex | None = None
    ) -> None:
        self.embedder = embedder
        self.index = index
        self.lessons = lessons
        self._lesson_cache: OrderedDict[tuple[object, ...], _Remembered] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._generation = 0
        self._stop_models: OrderedDict[tuple[object, ...], _FittedStopModel] = OrderedDict()
        self._stop_lock = threading.Lock()
        self._stop_fitting: set[tuple[object, ...]] = set()
        self._changes = 0  # changes to the index made through this retriever
        self._stop_count: tuple[int, int, float] | None = None  # (count, changes then, when read)

    def query_vector(self, landmarks: Sequence[str], instruction: str) -> np.ndarray:
        return self.embedder.embed([landmark_query_text(list(landmarks), instruction)])[0]

    def retrieve_sync(
        self, landmarks: Sequence[str], instruction: str, k: int, exclude: Exclusion | None = None
    ) -> list[tuple[Experience, float]]:
        """Top-k (0 ≤ k ≤ 10) active experiences with their cosine similarity, best first; with `exclude`, the
        best k of those it allows (over-fetching until k are found or the index is exhausted)."""
        if not 0 <= k <= MAX_SHOTS:
            raise ValueError(f"shots must be between 0 and {MAX_SHOTS}, got {k}")
        if k == 0:
            return []
        vector = self.query_vector(landmarks, instruction)
        want = 2 * k + OVERFETCH
        while True:
            hits = self.index.query(vector, want)
            active = [(exp, sim) for exp, sim in hits if exp.status == "active"]
            if exclude is not None:
                active = [
                    (exp, sim)
                    for exp, sim in active
                    if not exclude.excludes(exp.environment_id, _path_of(exp.metadata.get("path_id")))
                ]
            if exclude is None or len(active) >= k or len(hits) < want:
                break
            want *= 4
        active.sort(key=lambda hit: (-round(hit[1], TIE_DECIMALS), hit[0].created_at.timestamp(), hit[0].id))
        return active[:k]

    async def retrieve(
        self, landmarks: Sequence[str], instruction: str, k: int, exclude: Exclusion | None = None
    ) -> list[tuple[Experience, float]]:
        """Same as retrieve_sync, off the event loop (embedding and index search are blocking)."""
        return await asyncio.to_thread(self.retrieve_sync, landmarks, instruction, k, exclude)

    def vectors(self, experiences: Sequence[Experience], *, bulk: bool = False) -> np.ndarray:
        """Key embeddings of experiences (their landmark text); `bulk` for imports and re-indexing."""
        embed = self.embedder.embed_bulk if bulk else self.embedder.embed
        return embed([e.key_text() for e in experiences])

    def lesson_vectors(
        self, experiences: Sequence[Experience], *, bulk: bool = False
    ) -> list[list[np.ndarray]]:
        """Index vectors of each experience's lessons (one list per experience): `key_vector` of each lesson's
        key texts (or a stop-state judgment's scaled state), then the unit embeddings of its look texts side by
        side (`record_vector`); every distinct text embedded once in one call."""
        lessons = [lesson for e in experiences for lesson in e.lessons]
        keys = [lesson.key_texts() for lesson in lessons]
        looks = [lesson.look_texts() for lesson in lessons]
        texts = list(dict.fromkeys(t for parts in (*keys, *looks) for t in parts))
        embed = self.embedder.embed_bulk if bulk else self.embedder.embed
        flat = embed(texts) if texts else np.zeros((0, 0), dtype=np.float32)
        row = {t: i for i, t in enumerate(texts)}
        vectors = [
            record_vector(
                state_key(lesson.state).astype(np.float32)
                if lesson.kind == "stop_state"
                else key_vector([flat[row[t]] for t in key]),
                [flat[row[t]] for t in look],
            )
            for lesson, key, look in zip(lessons, keys, looks, strict=True)
        ]
        out, start = [], 0
        for e in experiences:
            out.append(vectors[start : start + len(e.lessons)])
            start += len(e.lessons)
        return out

    def add(self, experiences: Sequence[Experience], *, fresh: bool = False) -> None:
        """Embed and upsert experiences and their lessons (same id replaces, so re-adding never duplicates;
        `fresh`: they were just created, LessonIndex.upsert)."""
        if not experiences:
            return
        self.write(experiences, self.vectors(experiences), self.lesson_vectors(experiences), fresh=fresh)

    def write(
        self,
        experiences: Sequence[Experience],
        keys: np.ndarray,
        lesson_vectors: Sequence[Sequence[np.ndarray]],
        *,
        forget: bool = True,
        fresh: bool = False,
    ) -> None:
        """Upsert experiences (their retrieval view) and their lessons with vectors computed already, and forget
        the remembered lesson queries. A caller that knows the experiences are new (so no lesson is removed)
        passes `forget=False` and then forgets only what they change (`forget_lessons_beaten`), and `fresh`
        if none was ever indexed (LessonIndex.upsert). Blocking."""
        self.index.upsert([e.retrieval_view() for e in experiences], keys)
        if self.lessons is not None:
            self.lessons.upsert(list(experiences), lesson_vectors, fresh=fresh)
        if forget:
            self.forget_lessons()  # counts the change too
        else:
            self._changed()

    # -- lessons ------------------------------------------------------------------------------------------
    def forget_lessons(self) -> None:
        """Drop remembered lesson queries (the lesson index changed)."""
        self._changed()
        with self._cache_lock:
            self._generation += 1
            self._lesson_cache.clear()

    def _changed(self) -> None:
        with self._stop_lock:
            self._changes += 1

    def forget_lessons_beaten(
        self, experiences: Sequence[Experience], lesson_vectors: Sequence[Sequence[np.ndarray]]
    ) -> None:
        """Lessons were added (none removed): drop only the remembered queries one of them would enter, those
        where it reads at least as much like a goal as the last lesson remembered for it. Past
        BEATEN_CHECK_MAX new lessons (a large import) checking costs more than asking again: forget all."""
        added: dict[str, list[np.ndarray]] = {}
        for exp, vecs in zip(experiences, lesson_vectors, strict=True):
            for lesson, vec in zip(exp.lessons, vecs, strict=True):
                if lesson.kind in REMEMBERED_KINDS:  # option judgments are asked per step, never remembered
                    added.setdefault(lesson.kind, []).append(vec)
        if sum(len(v) for v in added.values()) > BEATEN_CHECK_MAX:
            self.forget_lessons()
            return
        with self._cache_lock:
            self._generation += 1
            for kind, new_vecs in added.items():
                keys = [key for key, memo in self._lesson_cache.items() if memo.kind == kind]
                if not keys:
                    continue
                memos = [self._lesson_cache[key] for key in keys]
                goals = np.concatenate([m.vectors for m in memos])
                floors = np.concatenate([m.floors for m in memos])
                owner = np.repeat(np.arange(len(memos)), [len(m.floors) for m in memos])
                new_keys = np.stack([v[: goals.shape[1]] for v in new_vecs])  # keys, without the looks
                beaten = (new_keys @ goals.T).max(axis=0) >= floors - BEATEN_TOLERANCE
                for i in np.unique(owner[beaten]):
                    del self._lesson_cache[keys[int(i)]]

    def lessons_for(
        self, goals: Sequence[str], kind: LessonKind, k: int, exclude: Exclusion | None = None
    ) -> list[list[LessonHit]]:
        """For each goal text, the k lessons of `kind` whose goals read most like it (best first), without
        those `exclude` forbids. Blocking (embedding, index search)."""
        if self.lessons is None or k <= 0 or not goals:
            return [[] for _ in goals]
        key = (tuple(goals), kind, k, exclude.model_dump_json() if exclude else None)
        now = time.monotonic()
        with self._cache_lock:
            cached = self._lesson_cache.get(key)
            if cached is not None and now - cached.at < LESSON_CACHE_TTL_S:
                self._lesson_cache.move_to_end(key)
                return cached.result
            generation = self._generation
        vectors = self.embedder.embed(list(goals))
        result, found, want = self._allowed(self.lessons, vectors, k, kind, exclude)
        floors = np.array([f[-1].similarity if len(f) >= want else -np.inf for f in found], dtype=np.float32)
        with self._cache_lock:
            if generation == self._generation:
                self._lesson_cache[key] = _Remembered(now, result, kind, np.asarray(vectors), floors)
                while len(self._lesson_cache) > LESSON_CACHE_SIZE:
                    self._lesson_cache.popitem(last=False)
        return result

    def option_judgments(
        self, goal: np.ndarray, options: np.ndarray, k: int, exclude: Exclusion | None = None
    ) -> list[list[LessonHit]]:
        """For each option vector (what a listed option looks like, embedded) under the sub-goal vector `goal`,
        the k option judgments whose (goal, option) pair reads most like it, best first, without those
        `exclude` forbids. Not remembered: the options differ at every step. Blocking (index search)."""
        if self.lessons is None or k <= 0 or len(options) == 0:
            return [[] for _ in range(len(options))]
        queries = np.stack([key_vector([goal, option]) for option in options])
        return self._allowed(self.lessons, queries, k, "option", exclude)[0]

    def stop_model(self, exclude: Exclusion | None, min_rows: int) -> StopModel | None:
        """The model of the stop-state judgments `exclude` allows (for an excluded path: those of other
        buildings; app/core/stopping.py), or None with fewer than `min_rows`. Fitted once and kept per exclusion
        while the store stays about the same size; refitted when the judgments have grown or shrunk by a
        quarter, or changed at all and the model is STOP_MODEL_TTL_S old (a quarantine takes effect within
        that). A refit runs in the background while steps keep using the model they had (a fit at 100k
        judgments takes seconds); only the first fit is waited for. Blocking."""
        if self.lessons is None or min_rows <= 0:
            return None
        if exclude is not None and exclude.path_id is not None:
            # One model per building, not per path: leaving out the whole building is stricter than leaving out
            # the path (still leakage-free), and a fit per session would cost seconds at every session's start.
            exclude = Exclusion(environment_id=exclude.environment_id)
        count = self._stop_state_count()
        key = (None if exclude is None else exclude.environment_id, min_rows)
        with self._stop_lock:
            fitted = self._stop_models.get(key)
            if fitted is not None:
                self._stop_models.move_to_end(key)
                if key in self._stop_fitting or not fitted.stale(count, time.monotonic()):
                    return fitted.model
                if fitted.model is not None:
                    self._stop_fitting.add(key)
                    threading.Thread(
                        target=self._refit_stop_model, args=(key, exclude, min_rows, count), daemon=True
                    ).start()
                    return fitted.model
        model = self._fit_stop_model(exclude, min_rows, count)
        self._keep_stop_model(key, _FittedStopModel(model, count, time.monotonic()))
        return model

    def _stop_state_count(self) -> int:
        """The index's stop-state judgment count, asked again only once this retriever has changed the index or
        the last answer is STOP_COUNT_TTL_S old (it decides only when a model is refitted)."""
        assert self.lessons is not None
        now = time.monotonic()
        with self._stop_lock:
            seen, changes = self._stop_count, self._changes
        if seen is not None and seen[1] == changes and now - seen[2] < STOP_COUNT_TTL_S:
            return seen[0]
        count = self.lessons.kind_count("stop_state")
        with self._stop_lock:
            self._stop_count = (count, changes, now)
        return count

    def _fit_stop_model(self, exclude: Exclusion | None, min_rows: int, count: int) -> StopModel | None:
        if self.lessons is None or count < min_rows:  # exclusion only removes judgments: no fetch needed
            return None
        hits = [
            h
            for h in self.lessons.lessons_of("stop_state")
            if exclude is None or not exclude.excludes(h.environment_id, h.path_id)
        ]
        # the same judgments in the same order, whatever order the index lists them in
        hits.sort(key=lambda h: (h.experience_id, h.lesson.step_index, sorted(h.lesson.state.items())))
        return StopModel.fit([h.lesson for h in hits], min_rows)

    def _refit_stop_model(
        self, key: tuple[object, ...], exclude: Exclusion | None, min_rows: int, count: int
    ) -> None:
        try:
            model = self._fit_stop_model(exclude, min_rows, count)
            self._keep_stop_model(key, _FittedStopModel(model, count, time.monotonic()))
        except Exception:  # noqa: BLE001 - a failed refit keeps the model in use; the next step tries again
            log.warning("refitting the stop model failed; keeping the one in use", exc_info=True)
        finally:
            with self._stop_lock:
                self._stop_fitting.discard(key)

    def _keep_stop_model(self, key: tuple[object, ...], fitted: _FittedStopModel) -> None:
        with self._stop_lock:
            self._stop_models[key] = fitted
            self._stop_models.move_to_end(key)
            while len(self._stop_models) > STOP_MODELS_KEPT:
                self._stop_models.popitem(last=False)

    @staticmethod
    def _allowed(
        index: LessonIndex, queries: np.ndarray, k: int, kind: LessonKind, exclude: Exclusion | None
    ) -> tuple[list[list[LessonHit]], list[list[LessonHit]], int]:
        """The k best lessons of `kind` per query that `exclude` allows (over-fetching until each query has k or
        the index is exhausted), with what the index last returned and how many were asked of it."""
        want = k if exclude is None else k + OVERFETCH
        while True:
            found = index.query(queries, want, kind)
            kept = found
            if exclude is not None:
                kept = [
                    [h for h in hits if not exclude.excludes(h.environment_id, h.path_id)] for hits in found
                ]
            if exclude is None or all(len(h) >= k or len(f) < want for h, f in zip(kept, found, strict=True)):
                return [hits[:k] for hits in kept], found, want
            want *= 4


@dataclass(frozen=True)
class SessionOptionJudgments:
    """The option judgments one session may see: a retriever's, without what its exclusion forbids (an
    OptionJudge). A store that cannot answer gives none: the robot decides without them."""

    retriever: ExperienceRetriever
    exclude: Exclusion | None = None

    def near(self, goal: np.ndarray, options: np.ndarray, k: int) -> list[list[LessonHit]]:
        try:
            return self.retriever.option_judgments(goal, options, k, self.exclude)
        except Exception:  # noqa: BLE001 - a lesson index that cannot answer must not stop the robot
            log.warning("option judgments failed; deciding without them", exc_info=True)
            return [[] for _ in range(len(options))]


@dataclass(frozen=True)
class SessionStopStates:
    """The model of the stop-state judgments one session may learn from: a retriever's, without what its
    exclusion forbids (a StopJudge). A store that cannot answer gives none: the policy then stops by its own
    rule."""

    retriever: ExperienceRetriever
    exclude: Exclusion | None = None

    def model(self, min_rows: int) -> StopModel | None:
        try:
            return self.retriever.stop_model(self.exclude, min_rows)
        except Exception:  # noqa: BLE001 - a lesson index that cannot answer must not stop the robot
            log.warning("stop-state judgments failed; stopping by the policy's own rule", exc_info=True)
            return None


def key_vector(parts: Sequence[np.ndarray]) -> np.ndarray:
    """A lesson's key from the unit embeddings of its key texts: side by side, scaled to unit length, so the
    cosine of two keys is the mean of their parts' cosines (for an option judgment: goal and option alike)."""
    if len(parts) == 1:
        return np.asarray(parts[0], dtype=np.float32)
    return (np.concatenate(parts) / np.sqrt(len(parts))).astype(np.float32)


def record_vector(key: np.ndarray, looks: Sequence[np.ndarray]) -> np.ndarray:
    """What a lesson index is given for one lesson: its key, then its look vectors (LOOK_PARTS), side by side;
    the index searches the key and hands the looks back with each hit (LessonHit.looks)."""
    if not looks:
        return np.asarray(key, dtype=np.float32)
    return np.concatenate([key, *looks]).astype(np.float32)


def _path_of(value: object) -> str | None:
    return None if value is None else str(value)


class FleetRetrievers:
    """One ExperienceRetriever per fleet, each over that fleet's own indexes, opened on first use: what a
    fleet retrieves can only be what was written for it (no filter to forget, no scan of other fleets)."""

    def __init__(
        self, default: ExperienceRetriever, open_fleet: Callable[[str], ExperienceRetriever] | None = None
    ) -> None:
        self.default = default
        self._open = open_fleet
        self._by_fleet: dict[str, ExperienceRetriever] = {DEFAULT_FLEET: default}
        self._lock = threading.Lock()

    def opened(self, fleet: str) -> ExperienceRetriever | None:
        """The fleet's retriever if this process has opened it already."""
        return self._by_fleet.get(fleet)

    def open_sync(self, fleet: str) -> ExperienceRetriever:
        """The fleet's retriever, opening its indexes when needed. Blocking (a vector-store round trip)."""
        with self._lock:
            found = self._by_fleet.get(fleet)
            if found is None:
                if self._open is None:
                    raise ValueError(f"this store has no indexes for fleet '{fleet}'")
                found = self._by_fleet[fleet] = self._open(fleet)
            return found

    async def get(self, fleet: str) -> ExperienceRetriever:
        """The fleet's retriever; the first call per fleet opens its indexes off the event loop."""
        found = self._by_fleet.get(fleet)
        if found is not None:
            return found
        return await asyncio.to_thread(self.open_sync, fleet)

    def all(self) -> list[tuple[str, ExperienceRetriever]]:
        """The fleets opened so far, with their retrievers."""
        with self._lock:
            return list(self._by_fleet.items())
