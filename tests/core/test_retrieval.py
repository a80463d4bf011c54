"""ExperienceRetriever over the in-memory index with the real all-MiniLM-L6-v2 embedder."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest

from app.adapters.memory_index import InMemoryExperienceIndex
from app.core.experience import landmark_query_text
from app.core.ports import Embedder, ExperienceIndex
from app.core.retrieval import MAX_SHOTS, ExperienceRetriever
from tests import factories as make


@pytest.fixture
def retriever(embedder) -> ExperienceRetriever:
    return ExperienceRetriever(embedder, InMemoryExperienceIndex())


def test_embedder_and_index_satisfy_their_protocols(embedder) -> None:
    assert isinstance(embedder, Embedder)
    assert isinstance(InMemoryExperienceIndex(), ExperienceIndex)
    vecs = embedder.embed(["kitchen, sofa", "garage, car"])
    assert vecs.shape == (2, embedder.dimension)
    assert np.allclose(np.linalg.norm(vecs, axis=1), 1.0, atol=1e-5)


def test_top_n_by_landmark_similarity(retriever: ExperienceRetriever) -> None:
    retriever.add(
        [
            make.experience("garage", ["garage", "car"]),
            make.experience("kitchen", ["kitchen", "sofa"]),
            make.experience("bath", ["bathroom", "bathtub"]),
        ]
    )
    hits = retriever.retrieve_sync(["kitchen", "sofa"], "Walk past the sofa into the kitchen.", 3)
    assert [e.id for e, _ in hits][0] == "kitchen"
    assert len(hits) == 3
    sims = [s for _, s in hits]
    assert sims == sorted(sims, reverse=True)
    assert sims[0] == pytest.approx(1.0, abs=1e-4)  # identical key text "kitchen, sofa"
    garage_sim = dict((e.id, s) for e, s in hits)["garage"]
    assert garage_sim < sims[0] - 0.2
    # k limits the count: only the best one
    assert [e.id for e, _ in retriever.retrieve_sync(["kitchen", "sofa"], "x", 1)] == ["kitchen"]


def test_equally_similar_experiences_are_ranked_oldest_first_whatever_their_ids(
    retriever: ExperienceRetriever,
) -> None:
    """Two stores that grew in the same order rank ties alike although their ids differ (HTTP vs in-process)."""
    old = make.experience("zz_first", ["kitchen", "sofa"], "Go to the kitchen.")
    new = make.experience("aa_second", ["kitchen", "sofa"], "Go to the kitchen.")
    new.created_at = old.created_at + timedelta(seconds=1)
    retriever.add([new, old])
    top = retriever.retrieve_sync(["kitchen", "sofa"], "Go to the kitchen.", 2)
    assert [e.id for e, _ in top] == ["zz_first", "aa_second"]
    assert round(top[0][1], 5) == round(top[1][1], 5)


def test_similarity_is_the_cosine_of_query_and_key(retriever: ExperienceRetriever, embedder) -> None:
    exp = make.experience("e", ["staircase", "bedroom"])
    retriever.add([exp])
    ((hit, sim),) = retriever.retrieve_sync(["bed"], "Go upstairs to the bed.", 1)
    q = embedder.embed(["bed"])[0]
    key = embedder.embed([exp.key_text()])[0]
    assert hit.id == "e"
    assert sim == pytest.approx(float(q @ key), abs=1e-5)
    assert np.allclose(retriever.query_vector(["bed"], "ignored"), q)


def test_query_without_landmarks_uses_the_instruction(retriever: ExperienceRetriever, embedder) -> None:
    assert landmark_query_text([], "  Walk FORWARD  ") == "walk forward"
    vec = retriever.query_vector([], "  Walk FORWARD  ")
    assert np.allclose(vec, embedder.embed(["walk forward"])[0])


def test_zero_shots_returns_nothing_and_never_queries(embedder) -> None:
    class ExplodingIndex(InMemoryExperienceIndex):
        def query(self, vector, k):  # noqa: ANN001, ANN202
            raise AssertionError("k=0 must not reach the index")

    r = ExperienceRetriever(embedder, ExplodingIndex())
    r.add([make.experience("a", ["kitchen"])])
    assert r.retrieve_sync(["kitchen"], "Go to the kitchen.", 0) == []


@pytest.mark.parametrize("k", [MAX_SHOTS + 1, 11, -1, 100])
def test_shots_out_of_range_raise(retriever: ExperienceRetriever, k: int) -> None:
    with pytest.raises(ValueError, match="shots"):
        retriever.retrieve_sync(["kitchen"], "Go to the kitchen.", k)


def test_ten_shots_is_allowed_and_returns_at_most_what_is_stored(retriever: ExperienceRetriever) -> None:
    retriever.add([make.experience(f"e{i}", [w]) for i, w in enumerate(["kitchen", "garage", "bedroom"])])
    assert len(retriever.retrieve_sync(["kitchen"], "x", MAX_SHOTS)) == 3


def test_empty_index_returns_nothing(retriever: ExperienceRetriever) -> None:
    assert retriever.retrieve_sync(["kitchen"], "Go to the kitchen.", 2) == []


def test_quarantined_and_archived_are_never_returned(retriever: ExperienceRetriever) -> None:
    retriever.add(
        [
            make.experience("q", ["kitchen", "sofa"], status="quarantined"),
            make.experience("a", ["kitchen", "sofa"], status="archived"),
            make.experience("ok", ["garage", "car"]),
        ]
    )
    assert retriever.index.count() == 1  # non-active experiences live in SQL only, never in the index
    hits = retriever.retrieve_sync(["kitchen", "sofa"], "x", 10)
    assert [e.id for e, _ in hits] == ["ok"]


def test_status_change_by_upsert_hides_then_restores(retriever: ExperienceRetriever) -> None:
    exp = make.experience("k", ["kitchen", "sofa"])
    retriever.add([exp, make.experience("g", ["garage", "car"])])
    assert retriever.retrieve_sync(["kitchen", "sofa"], "x", 1)[0][0].id == "k"
    retriever.add([exp.model_copy(update={"status": "quarantined"})])
    assert [e.id for e, _ in retriever.retrieve_sync(["kitchen", "sofa"], "x", 2)] == ["g"]
    retriever.add([exp])
    assert [e.id for e, _ in retriever.retrieve_sync(["kitchen", "sofa"], "x", 2)][0] == "k"
    assert retriever.index.count() == 2


def test_readding_same_id_replaces_instead_of_duplicating(retriever: ExperienceRetriever) -> None:
    retriever.add([make.experience("same", ["kitchen", "sofa"])])
    retriever.add([make.experience("same", ["kitchen", "sofa"])])
    assert retriever.index.count() == 1
    # a re-add with new landmarks replaces the stored key vector too
    retriever.add([make.experience("same", ["garage", "car"], instruction="Park in the garage.")])
    assert retriever.index.count() == 1
    ((hit, sim),) = retriever.retrieve_sync(["garage", "car"], "x", 5)
    assert hit.landmarks == ["garage", "car"] and sim == pytest.approx(1.0, abs=1e-4)


def test_add_nothing_is_a_no_op(retriever: ExperienceRetriever) -> None:
    retriever.add([])
    assert retriever.index.count() == 0


def test_delete_removes_from_results(retriever: ExperienceRetriever) -> None:
    retriever.add([make.experience("k", ["kitchen"]), make.experience("g", ["garage"])])
    retriever.index.delete(["k", "missing"])
    assert retriever.index.count() == 1
    assert [e.id for e, _ in retriever.retrieve_sync(["kitchen"], "x", 5)] == ["g"]


async def test_async_retrieve_matches_sync(retriever: ExperienceRetriever) -> None:
    retriever.add([make.experience("k", ["kitchen", "sofa"]), make.experience("g", ["garage", "car"])])
    got = await retriever.retrieve(["kitchen", "sofa"], "x", 2)
    want = retriever.retrieve_sync(["kitchen", "sofa"], "x", 2)
    assert [(e.id, round(s, 5)) for e, s in got] == [(e.id, round(s, 5)) for e, s in want]
    with pytest.raises(ValueError):
        await retriever.retrieve(["kitchen"], "x", 11)
