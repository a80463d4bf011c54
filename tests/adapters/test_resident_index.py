"""The in-process copy of the option judgments (app/adapters/resident_index.py) and how the Chroma lesson index keeps
it level with Chroma: its own writes at once, another process's at the next check."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.adapters import chroma_lessons, resident_index
from app.adapters.chroma_index import make_client
from app.adapters.chroma_lessons import ChromaLessonIndex
from app.adapters.resident_index import ResidentIndex
from app.core.lessons import Lesson
from app.core.ports import LessonHit, StoreUnavailable
from app.core.retrieval import ExperienceRetriever, key_vector
from tests import factories as make


def _hit(i: int, experience: str) -> LessonHit:
    lesson = Lesson(
        kind="option", goal=f"goal {i}", step_index=0, option_text=f"option {i}", verdict="the_way"
    )
    return LessonHit(lesson, 0.0, experience, None, None)


def _unit(rows: int, width: int, seed: int) -> np.ndarray:
    vecs = np.random.default_rng(seed).standard_normal((rows, width)).astype(np.float32)
    return vecs / np.linalg.norm(vecs, axis=1, keepdims=True)


def _exact(keys: np.ndarray, query: np.ndarray, k: int) -> list[int]:
    return [int(i) for i in np.argsort(-(keys @ query), kind="stable")[:k]]


def test_a_search_finds_the_nearest_records_with_their_cosines() -> None:
    keys = _unit(300, 32, 0)
    index = ResidentIndex(32)
    assert index.add([f"r{i}" for i in range(300)], keys, [_hit(i, f"e{i % 30}") for i in range(300)]) == 300
    queries = _unit(3, 32, 1)
    for query, hits in zip(queries, index.search(queries, 10), strict=True):
        want = _exact(keys, query, 10)
        assert [h.lesson.goal for h in hits] == [f"goal {i}" for i in want]
        assert [h.similarity for h in hits] == pytest.approx([float(keys[i] @ query) for i in want], abs=1e-5)
    assert index.search(queries, 0) == [[], [], []]
    assert len(index.search(queries[:1], 500)[0]) == 300  # no more than it holds


def test_a_record_is_held_once_and_keys_of_another_width_are_refused() -> None:
    index = ResidentIndex(8)
    keys = _unit(3, 8, 2)
    assert index.add(["a", "b", "a"], keys, [_hit(0, "e"), _hit(1, "e"), _hit(2, "e")]) == 2
    assert index.add(["a", "c"], keys[:2], [_hit(0, "e"), _hit(3, "e")]) == 1
    assert len(index) == 3 and index.ids() == {"a", "b", "c"}
    with pytest.raises(ValueError, match="16 wide; this index holds 8"):
        index.add(["d"], _unit(1, 16, 3), [_hit(4, "e")])


def test_removed_records_are_never_found_and_a_graph_mostly_removed_is_built_anew() -> None:
    keys = _unit(200, 16, 4)
    index = ResidentIndex(16)
    index.add([f"r{i}" for i in range(200)], keys, [_hit(i, f"e{i // 10}") for i in range(200)])
    assert index.remove_experiences(["e0", "e1"]) == 20  # records 0-19
    assert index.remove_ids(["r25", "r26", "r0"]) == 2  # r0 went with e0
    live = [i for i in range(200) if i >= 20 and i not in (25, 26)]
    query = keys[5]  # the key of a removed record: it must not come back
    (hits,) = index.search(query[None, :], 10)
    assert [h.lesson.goal for h in hits] == [f"goal {live[j]}" for j in _exact(keys[live], query, 10)]
    graph = index._graph
    index.remove_experiences([f"e{i}" for i in range(2, 10)])  # past REBUILD_SHARE of the graph removed
    assert index._graph is not graph and index._graph.ntotal == len(index) == 100
    (hits,) = index.search(query[None, :], 10)
    assert [h.lesson.goal for h in hits] == [f"goal {100 + j}" for j in _exact(keys[100:], query, 10)]
    assert index.remove_experiences([f"e{i}" for i in range(10, 20)]) == 100
    assert index.search(query[None, :], 5) == [[]]


def test_the_same_records_build_the_same_graph_and_torch_keeps_its_threads() -> None:
    """One OpenMP thread for FAISS's calls, set for the call only: the graph is byte for byte the same on every
    build (a frozen store answers alike on every load), and torch, which shares the OpenMP runtime, keeps the
    threads it was given."""
    import faiss
    import torch

    before, openmp = torch.get_num_threads(), faiss.omp_get_max_threads()
    torch.set_num_threads(2)
    faiss.omp_set_num_threads(2)  # this thread's OpenMP setting, which torch's parallel regions read too
    try:
        keys = _unit(2000, 64, 6)
        ids, hits = [f"r{i}" for i in range(2000)], [_hit(i, f"e{i % 50}") for i in range(2000)]
        graphs = []
        for _ in range(2):
            index = ResidentIndex(64)
            index.add(ids[:1500], keys[:1500], hits[:1500])
            index.add(ids[1500:], keys[1500:], hits[1500:])
            index.search(keys[:3], 10)
            graphs.append(faiss.serialize_index(index._graph).tobytes())
            assert torch.get_num_threads() == 2 and faiss.omp_get_max_threads() == 2
        assert graphs[0] == graphs[1]
    finally:
        torch.set_num_threads(before)
        faiss.omp_set_num_threads(openmp)


def _option(goal: str, option: str, verdict: str) -> Lesson:
    return Lesson(kind="option", goal=goal, step_index=0, option_text=option, verdict=verdict)  # type: ignore[arg-type]


def _experience(eid: str, option: str, verdict: str = "the_way", version: int = 1) -> Any:
    return make.experience(
        eid,
        ["hallway"],
        environment_id="scanA",
        version=version,
        lessons=[_option("Exit the bathroom", option, verdict)],
    )


class _Counted:
    """A Chroma collection that counts the calls a step could make."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.calls = inner, 0

    def __getattr__(self, name: str) -> Any:
        if name in ("query", "get"):
            self.calls += 1
        return getattr(self.inner, name)


def _two_processes(embedder: Any, path: Path) -> tuple[ExperienceRetriever, ExperienceRetriever]:
    """Two retrievers over one store, as two API processes (or an API and a worker) open it."""
    from app.adapters.chroma_index import ChromaExperienceIndex

    client = make_client(path=path)
    dims = {"model_name": embedder.model_name, "dimension": embedder.dimension}
    return tuple(  # type: ignore[return-value]
        ExperienceRetriever(
            embedder, ChromaExperienceIndex(client, **dims), ChromaLessonIndex(client, **dims)
        )
        for _ in range(2)
    )


def _warmed_with_a_door(
    embedder: Any, path: Path
) -> tuple[ExperienceRetriever, ExperienceRetriever, ChromaLessonIndex]:
    """Two processes over a store holding one judgment (a door, the way); the first warmed, as an API warms."""
    api, worker = _two_processes(embedder, path / "chroma")
    api.add([_experience("exp_door", "a door")])
    lessons = api.lessons
    assert isinstance(lessons, ChromaLessonIndex)
    lessons.warm("option")
    return api, worker, lessons


def _three_judged(embedder: Any, path: Path) -> tuple[ExperienceRetriever, ChromaLessonIndex]:
    """A store of three judgments (a door, a sink, stairs: each the way), not warmed."""
    api, _ = _two_processes(embedder, path / "chroma")
    api.add([_experience(f"exp_{i}", text) for i, text in enumerate(["a door", "a sink", "stairs"])])
    assert isinstance(api.lessons, ChromaLessonIndex)
    return api, api.lessons


def _ask(retriever: ExperienceRetriever, embedder: Any, option: str, k: int = 5) -> list[tuple[str, str]]:
    goal = embedder.embed(["Leave the bathroom"])[0]
    (hits,) = retriever.option_judgments(goal, embedder.embed([option]), k)
    return [(h.experience_id, str(h.lesson.verdict)) for h in hits]


def test_a_warmed_index_answers_a_step_from_its_copy_as_chroma_would(embedder: Any, tmp_path: Path) -> None:
    api, _ = _two_processes(embedder, tmp_path / "chroma")
    api.add([_experience(f"exp_{i}", text) for i, text in enumerate(["a door", "a sink", "stairs", "a bed"])])
    from_chroma = _ask(api, embedder, "a corridor with a door", k=3)
    lessons = api.lessons
    assert isinstance(lessons, ChromaLessonIndex)
    assert lessons.warm("option") == 4
    counted = lessons._collections["option"] = _Counted(lessons._collections["option"])  # type: ignore[assignment]
    assert _ask(api, embedder, "a corridor with a door", k=3) == from_chroma
    assert counted.calls == 0


def test_own_writes_show_at_once_and_another_process_writes_at_the_next_check(
    embedder: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    api, worker, lessons = _warmed_with_a_door(embedder, tmp_path)
    api.add([_experience("exp_sink", "a sink")])  # this process's own write
    assert ("exp_sink", "the_way") in _ask(api, embedder, "a sink")
    lessons.delete(["exp_sink"])
    assert [e for e, _ in _ask(api, embedder, "a sink")] == ["exp_door"]
    # Another process flips a verdict and adds an experience: this copy answers as before until it is checked.
    worker.add([_experience("exp_door", "a door", "not_the_way", version=2), _experience("exp_bed", "a bed")])
    assert _ask(api, embedder, "a door") == [("exp_door", "the_way")]
    lessons.sync_resident()
    assert sorted(_ask(api, embedder, "a door")) == [("exp_bed", "the_way"), ("exp_door", "not_the_way")]
    # Past RESIDENT_SYNC_S a step starts the check in a thread of its own and is answered meanwhile.
    worker.lessons.delete(["exp_bed"])  # type: ignore[union-attr]
    monkeypatch.setattr(chroma_lessons, "RESIDENT_SYNC_S", 0.0)
    assert len(_ask(api, embedder, "a door")) in (1, 2)
    deadline = time.monotonic() + 20
    while _ask(api, embedder, "a door") != [("exp_door", "not_the_way")] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _ask(api, embedder, "a door") == [("exp_door", "not_the_way")]


def test_a_check_that_fails_is_logged_and_steps_go_on_from_the_copy(
    embedder: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    api, _, lessons = _warmed_with_a_door(embedder, tmp_path)

    class Down:
        def get(self, **_: Any) -> Any:
            raise ConnectionError("the store is down")

    monkeypatch.setattr(chroma_lessons, "RESIDENT_SYNC_S", 0.0)
    lessons._collections["option"] = Down()
    with caplog.at_level(logging.WARNING):
        assert _ask(api, embedder, "a door") == [("exp_door", "the_way")]
        deadline = time.monotonic() + 20
        while "checking the in-process option judgments" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.05)
    assert "checking the in-process option judgments against Chroma failed" in caplog.text
    assert _ask(api, embedder, "a door") == [("exp_door", "the_way")]


def test_a_store_too_large_to_copy_is_searched_in_chroma_and_a_cleared_one_starts_empty(
    embedder: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    api, lessons = _three_judged(embedder, tmp_path)
    monkeypatch.setattr(chroma_lessons, "RESIDENT_MAX", 2)
    assert lessons.warm("option") == 3 and lessons._resident is None  # kept fetched instead, as before
    counted = lessons._collections["option"] = _Counted(lessons._collections["option"])  # type: ignore[assignment]
    assert _ask(api, embedder, "a door")[0] == ("exp_0", "the_way") and counted.calls == 1
    monkeypatch.setattr(chroma_lessons, "RESIDENT_MAX", resident_index.RESIDENT_MAX)
    lessons._collections["option"] = counted.inner
    assert lessons.warm("option") == 3 and lessons._resident is not None
    lessons.clear()
    assert lessons._resident is not None and lessons._resident.ready and len(lessons._resident) == 0
    assert _ask(api, embedder, "a door") == []
    api.add([_experience("exp_9", "a window")])
    assert _ask(api, embedder, "a window") == [("exp_9", "the_way")]


def test_the_copy_holds_what_a_key_vector_pair_reads_like(embedder: Any, tmp_path: Path) -> None:
    """Keys in the copy are the records' own (goal and option side by side), so a similarity is the mean of the
    goal's and the option's cosines, as in Chroma."""
    api, _, lessons = _warmed_with_a_door(embedder, tmp_path)
    goal, stored_goal, option, stored = embedder.embed(
        ["Leave the bathroom", "Exit the bathroom", "a gate", "a door"]
    )
    (hits,) = api.option_judgments(goal, option[None, :], 1)
    want = float(key_vector([goal, option]) @ key_vector([stored_goal, stored]))
    assert hits[0].similarity == pytest.approx(want, abs=1e-5)
    assert hits[0].similarity == pytest.approx((goal @ stored_goal + option @ stored) / 2, abs=1e-5)


def test_a_copy_that_fails_half_way_is_dropped_and_steps_ask_chroma(
    embedder: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    api, lessons = _three_judged(embedder, tmp_path)
    inner = lessons._collections["option"]

    class GoneAfterOnePage:
        def __getattr__(self, name: str) -> Any:
            return getattr(inner, name)

        def get(self, **kwargs: Any) -> Any:
            if kwargs.get("offset", 0) > 0:
                raise ConnectionError("the store went away")
            return inner.get(**kwargs)

    lessons._collections["option"] = GoneAfterOnePage()
    monkeypatch.setattr(chroma_lessons, "RESIDENT_PAGE", 2)
    with pytest.raises(StoreUnavailable, match="cannot be reached"):
        lessons.warm("option")
    assert lessons._resident is None  # not a half copy that would only grow
    lessons._collections["option"] = inner
    assert _ask(api, embedder, "a door")[0] == ("exp_0", "the_way")  # from Chroma
