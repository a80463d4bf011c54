"""Lesson index records: what every LessonIndex stores (id, key vector, which experience, where from) and how a
stored record becomes LessonHits. A searched kind's record is one lesson; the stop-state judgments, which no step
searches by vector (the stop model reads them all), are kept as few records as possible: an experience's
judgments together, up to STOP_STATES_PER_RECORD a record (docs/self-evolution.md, "Where they live")."""

from __future__ import annotations

import base64
import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.core.experience import Experience
from app.core.lessons import KEY_PARTS, LOOK_PARTS, Lesson, LessonKind
from app.core.ports import LessonHit
from app.core.stopping import STATE_SCALES

KINDS: tuple[LessonKind, ...] = ("move", "stop", "option", "stop_state")
# Text keys are compared by cosine; the stop-state collection was made in Chroma's l2 space (its keys are scaled
# states) and stays so, so that stores made before keep opening; it is never searched.
EUCLIDEAN_KINDS: tuple[LessonKind, ...] = ("stop_state",)
LOOKS_KEY = "looks"  # the metadata field holding a record's look vectors: float32 bytes, base64 (~4 kB)
# Kinds read whole, never searched by vector: their records each hold several lessons of one experience (a
# Chroma add costs about as much per record as per call, so a reflection's eight judgments in one record save
# most of that call), with how many in LESSONS_KEY.
WHOLE_KINDS: tuple[LessonKind, ...] = ("stop_state",)
LESSONS_KEY = "lessons"
STOP_STATES_PER_RECORD = 16  # a record's body stays a few kB (what a record carries costs Chroma's writer)
# A record as an index stores it: id, body (a lesson's JSON; for a whole-read kind a JSON list of lessons), key
# vector, metadata.
Record = tuple[str, str, np.ndarray, dict[str, str | float]]


def key_dimension(kind: LessonKind, embedding_dimension: int) -> int:
    """How wide the keys of `kind` are: KEY_PARTS embeddings side by side, or the stop state's numbers."""
    if kind in EUCLIDEAN_KINDS:
        return len(STATE_SCALES)
    return embedding_dimension * KEY_PARTS[kind]


def refuse_whole_kind(kind: LessonKind) -> None:
    """ValueError with a sentence for a vector search (or a warm-up for one) of a kind read whole."""
    if kind in WHOLE_KINDS:
        raise ValueError(f"{kind} lessons are read whole (lessons_of), never searched by vector")


def lesson_records(
    experiences: Sequence[Experience], vectors: Sequence[Sequence[np.ndarray]], dimension: int
) -> dict[LessonKind, list[Record]]:
    """The records of every lesson of the active experiences, by kind; where a lesson's vector carries its look
    vectors too (`record_vector`), they travel in the metadata. A whole-read kind's lessons of one experience
    share records (in order, STOP_STATES_PER_RECORD at most), keyed by the mean of their keys."""
    records: dict[LessonKind, list[Record]] = {k: [] for k in KINDS}
    for exp, vecs in zip(experiences, vectors, strict=True):
        if exp.status != "active":
            continue
        if len(vecs) != len(exp.lessons):
            raise ValueError(f"experience {exp.id} has {len(exp.lessons)} lessons but {len(vecs)} vectors")
        meta: dict[str, str | float] = {"experience_id": exp.id, "version": exp.version}
        if exp.environment_id:
            meta["environment_id"] = exp.environment_id
        path = exp.metadata.get("path_id")
        if path is not None:
            meta["path_id"] = str(path)
        whole: dict[LessonKind, list[tuple[Lesson, np.ndarray]]] = {k: [] for k in WHOLE_KINDS}
        for i, (lesson, vec) in enumerate(zip(exp.lessons, vecs, strict=True)):
            key, looks = split_vector(lesson.kind, np.asarray(vec, dtype=np.float32), dimension)
            if lesson.kind in whole:
                whole[lesson.kind].append((lesson, key))
                continue
            extra: dict[str, str | float] = {"trust": lesson.trust}
            if looks is not None:
                extra[LOOKS_KEY] = base64.b64encode(looks.tobytes()).decode("ascii")
            records[lesson.kind].append(
                (record_id(exp, i, lesson), lesson_body(lesson), key, {**meta, **extra})
            )
        for kind, judged in whole.items():
            for start in range(0, len(judged), STOP_STATES_PER_RECORD):
                part = judged[start : start + STOP_STATES_PER_RECORD]
                body = "[" + ",".join(lesson_body(lesson) for lesson, _ in part) + "]"
                key = np.mean([k for _, k in part], axis=0).astype(np.float32)
                rid = whole_record_id(exp, kind, start, body)
                records[kind].append((rid, body, key, {**meta, LESSONS_KEY: len(part)}))
    return records


def lesson_body(lesson: Lesson) -> str:
    """A lesson's JSON without its empty fields (an option judgment has no right or wrong way, a move lesson no
    state): a third shorter in a reflection's mix, and what a Chroma record carries costs its writer.
    Reading it back gives the same lesson."""
    empty = {name for name, value in lesson if value is None or value == "" or value == {}}
    return lesson.model_dump_json(exclude=empty)


def split_vector(
    kind: LessonKind, vector: np.ndarray, dimension: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """A lesson's index vector (`record_vector`) as (key, LOOK_PARTS look vectors), or (key, None) where it is a
    key alone: an index given keys only hands back hits without looks, and the policy embeds their texts."""
    key_width = key_dimension(kind, dimension)
    if len(vector) == key_width:
        return vector, None
    if LOOK_PARTS[kind] and len(vector) == key_width + LOOK_PARTS[kind] * dimension:
        return vector[:key_width], vector[key_width:].reshape(LOOK_PARTS[kind], dimension)
    raise ValueError(
        f"a {kind} lesson's vector has {len(vector)} numbers; its key has {key_width}"
        + (f", its key and looks {key_width + LOOK_PARTS[kind] * dimension}" if LOOK_PARTS[kind] else "")
    )


def record_id(experience: Experience, position: int, lesson: Lesson) -> str:
    """The index id of an experience's `position`-th lesson, ending in a digest of the lesson and where it came
    from: an id always stands for the same record, so an index may keep what it fetched for it."""
    where = f"{experience.environment_id}\n{experience.metadata.get('path_id')}\n{lesson.model_dump_json()}"
    return f"{experience.id}:{position}:{hashlib.blake2b(where.encode(), digest_size=8).hexdigest()}"


def whole_record_id(experience: Experience, kind: LessonKind, start: int, body: str) -> str:
    """The index id of the record of `experience`'s `kind` lessons from the `start`-th on, ending in a digest of
    them and where they came from (as `record_id`: an id always stands for the same record)."""
    where = f"{experience.environment_id}\n{experience.metadata.get('path_id')}\n{body}"
    digest = hashlib.blake2b(where.encode(), digest_size=8).hexdigest()
    return f"{experience.id}:{kind}{start}:{digest}"


def lessons_in(metadata: dict[str, Any] | None) -> int:
    """How many lessons a record holds (a record written before whole-read kinds were packed holds one)."""
    return int((metadata or {}).get(LESSONS_KEY, 1) or 1)


# lesson_entries' version of an experience one of whose records lacks what this code writes (a move lesson's
# look vectors, before eadfdd4): no SQL version matches it, so `sevln reindex --check` reports it, and a reindex
# writes it anew.
STALE_VERSION = -1


def lesson_entries(
    metadatas: Sequence[dict[str, Any] | None], kinds: Sequence[LessonKind] | None = None
) -> dict[str, tuple[int, int]]:
    """(lessons, experience version) by experience id, from the metadata of indexed lesson records (version 0
    for records written before they carried one; STALE_VERSION where, `kinds` given, a record of a kind that
    has look vectors came without them): what `sevln reindex --check` compares with SQL."""
    out: dict[str, tuple[int, int]] = {}
    for i, meta in enumerate(metadatas):
        m = meta or {}
        eid = str(m.get("experience_id", ""))
        count, seen = out.get(eid, (0, 0))
        stale = seen == STALE_VERSION or (
            kinds is not None and LOOK_PARTS[kinds[i]] > 0 and LOOKS_KEY not in m
        )
        out[eid] = (count + lessons_in(m), STALE_VERSION if stale else int(m.get("version", 0) or 0))
    return out


def hit_of(body: str, metadata: dict[str, Any], similarity: float) -> LessonHit:
    """The hit of a searched kind's record (one lesson)."""
    return _hit(Lesson.model_validate_json(body), metadata, similarity)


def hits_of(body: str, metadata: dict[str, Any]) -> list[LessonHit]:
    """Every lesson a record holds, as hits of similarity 0: a whole-read kind's record holds a JSON list of
    them; a record of one lesson (any other kind, or a judgment written before they were packed) holds it."""
    if body.startswith("["):
        return [_hit(Lesson.model_validate(raw), metadata, 0.0) for raw in json.loads(body)]
    return [hit_of(body, metadata, 0.0)]


def _hit(lesson: Lesson, metadata: dict[str, Any], similarity: float) -> LessonHit:
    path = metadata.get("path_id")
    env = metadata.get("environment_id")
    packed = metadata.get(LOOKS_KEY)
    looks = None
    if isinstance(packed, str) and LOOK_PARTS[lesson.kind]:
        looks = np.frombuffer(base64.b64decode(packed), dtype=np.float32).reshape(LOOK_PARTS[lesson.kind], -1)
    return LessonHit(
        lesson=lesson,
        similarity=similarity,
        experience_id=str(metadata.get("experience_id", "")),
        environment_id=None if env is None else str(env),
        path_id=None if path is None else str(path),
        looks=looks,
    )


def with_similarity(hit: LessonHit, similarity: float) -> LessonHit:
    """The hit with this query's similarity (the constructor: twice as fast as dataclasses.replace, and a step
    makes a few hundred)."""
    return LessonHit(hit.lesson, similarity, hit.experience_id, hit.environment_id, hit.path_id, hit.looks)
