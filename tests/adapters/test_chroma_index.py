"""The Chroma adapter against the in-memory reference: same answers, only active ones, our own vectors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.adapters.chroma_index import (
    ChromaExperienceIndex,
    collection_name,
    fleet_collection,
    fleet_tag,
    legacy_fleet_collection,
    make_client,
)
from app.adapters.memory_index import InMemoryExperienceIndex
from app.adapters.record_body import pack_body, unpack_body
from app.core.experience import Experience


def _exps() -> list[Experience]:
    lms = [["sofa", "kitchen"], ["stairs", "bedroom"], ["bathtub"], ["sofa", "television"], ["garage"]]
    return [
        Experience(id=f"e{i}", landmarks=lm, instruction=f"go {i}", status="archived" if i == 3 else "active")
        for i, lm in enumerate(lms)
    ]


def test_matches_in_memory_index_and_persists(tmp_path: Path, embedder: Any) -> None:
    exps = _exps()
    vecs = embedder.embed([e.key_text() for e in exps])
    chroma = ChromaExperienceIndex(
        make_client(path=tmp_path / "c"), model_name=embedder.model_name, dimension=embedder.dimension
    )
    memory = InMemoryExperienceIndex()
    for index in (chroma, memory):
        index.upsert(exps, vecs)
    query = embedder.embed(["sofa, kitchen"])[0]
    got = chroma.query(query, 3)
    want = memory.query(query, 3)
    assert [e.id for e, _ in got] == [e.id for e, _ in want]
    assert np.allclose([s for _, s in got], [s for _, s in want], atol=1e-4)
    assert "e3" not in {e.id for e, _ in chroma.query(query, 10)}
    assert got[0][0] == exps[0]
    assert chroma.count() == 4  # the archived e3 is kept in SQL only, never in the index

    chroma.delete(["e0"])
    assert chroma.count() == 3 and "e0" not in {e.id for e, _ in chroma.query(query, 10)}
    reopened = ChromaExperienceIndex(
        make_client(path=tmp_path / "c"), model_name=embedder.model_name, dimension=embedder.dimension
    )
    assert sorted(reopened.ids()) == ["e1", "e2", "e4"]
    reopened.upsert([exps[1].model_copy(update={"status": "quarantined"})], vecs[1:2])
    assert sorted(reopened.ids()) == ["e2", "e4"]
    assert reopened._collection.configuration.get("embedding_function") is None
    reopened.clear()
    assert reopened.count() == 0


def test_collection_is_named_after_the_model() -> None:
    assert collection_name("all-MiniLM-L6-v2") == "sevln-exp-all-MiniLM-L6-v2"
    assert collection_name("org/model v2") == "sevln-exp-org-model-v2"


def test_an_upsert_larger_than_chromas_max_batch_is_written_in_chunks(tmp_path: Path) -> None:
    """An import of more rows than Chroma takes in one write (5,461 locally) used to fail with a 503."""
    client = make_client(path=tmp_path / "c")
    limit = int(client.get_max_batch_size())
    n = limit + 500
    index = ChromaExperienceIndex(client, model_name="test-model", dimension=8)
    exps = [Experience(id=f"exp_{i}", landmarks=["x"], instruction="go") for i in range(n)]
    vecs = np.random.default_rng(0).standard_normal((n, 8)).astype(np.float32)
    index.upsert(exps, vecs)
    assert index.count() == n
    gone = [e.model_copy(update={"status": "archived"}) for e in exps]
    index.upsert(gone, vecs)  # the deletes are chunked too
    assert index.count() == 0


def test_each_fleet_has_its_own_collections(tmp_path: Path, embedder: Any) -> None:
    """The default fleet keeps the collection names from before fleets; another fleet's are `name--fleet`,
    within Chroma's 63 characters, and what one fleet writes the other never finds."""
    from app.adapters.chroma_lessons import lesson_collection_name
    from app.bootstrap import fleet_retriever_opener
    from app.core.retrieval import FleetRetrievers

    long_model = "sentence-transformers/" + "x" * 80
    assert collection_name(long_model) == collection_name(long_model, "default")
    north = collection_name(long_model, "north-1")
    assert north.endswith("--" + fleet_tag("north-1")) and len(north) <= 63
    assert len(collection_name(long_model, "z" * 24)) <= 63
    assert lesson_collection_name("move", "m", "north-1") == "sevln-lessons-move-m--" + fleet_tag("north-1")

    client = make_client(path=tmp_path / "c")
    default = ChromaExperienceIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)
    from app.adapters.chroma_lessons import ChromaLessonIndex
    from app.core.retrieval import ExperienceRetriever

    lessons = ChromaLessonIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)
    retrievers = FleetRetrievers(
        ExperienceRetriever(embedder, default, lessons), fleet_retriever_opener(client, embedder)
    )
    north_r = retrievers.open_sync("north")
    assert retrievers.open_sync("north") is north_r and retrievers.opened("south") is None
    north_r.add([Experience(id="n1", landmarks=["sofa"], instruction="go to the sofa")])
    retrievers.default.add([Experience(id="d1", landmarks=["stove"], instruction="go to the stove")])
    assert [e.id for e, _ in north_r.retrieve_sync(["sofa"], "go to the sofa", 5)] == ["n1"]
    assert [e.id for e, _ in retrievers.default.retrieve_sync(["sofa"], "go to the sofa", 5)] == ["d1"]
    names = {c.name if hasattr(c, "name") else str(c) for c in client.list_collections()}
    assert (
        collection_name(embedder.model_name, "north") in names
        and collection_name(embedder.model_name) in names
    )


def test_an_experience_record_keeps_its_body_out_of_the_full_text_index_and_old_records_still_read(
    tmp_path: Path, embedder: Any
) -> None:
    """The experience JSON travels in the record's metadata, not its document (which Chroma full-text indexes
    at a cost no query uses); a record written before, its JSON in the document, is still found and read."""
    exps = _exps()[:2]
    vecs = embedder.embed([e.key_text() for e in exps])
    index = ChromaExperienceIndex(
        make_client(path=tmp_path / "c"), model_name=embedder.model_name, dimension=embedder.dimension
    )
    index.upsert(exps[:1], vecs[:1])
    stored = index._collection.get(ids=[exps[0].id], include=["documents", "metadatas"])
    assert stored["documents"] == [None]
    assert unpack_body(stored["metadatas"][0]["body"]) == exps[0].model_dump_json()
    index._collection.add(  # as an index written before kept it
        ids=[exps[1].id],
        embeddings=vecs[1:2],
        documents=[exps[1].model_dump_json()],
        metadatas=[{"status": "active", "version": exps[1].version}],
    )
    found = {e.id: e for e, _ in index.query(vecs[1], 2)}
    assert found == {exps[0].id: exps[0], exps[1].id: exps[1]}
    assert index.versions() == {exps[0].id: exps[0].version, exps[1].id: exps[1].version}


def test_a_long_body_is_stored_compressed_and_a_short_one_as_it_is() -> None:
    """An experience's JSON (kilobytes) is stored as base64 of its zlib stream, which costs Chroma's writer a
    fraction of the plain string; a lesson's (a few hundred characters) stays readable JSON; both read back."""
    short = '{"kind":"stop","goal":"the door"}'
    long = "[" + ",".join([short] * 60) + "]"
    assert pack_body(short) == short and unpack_body(short) == short
    packed = pack_body(long)
    assert packed[0] not in "{[" and len(packed) < len(long) / 4
    assert unpack_body(packed) == long


def _unpersisted(path: Path) -> int:
    """How many records Chroma's log holds that its HNSW index has not yet persisted: what its local writer
    reads back on every write (the log is purged up to what every segment has persisted)."""
    import sqlite3

    with sqlite3.connect(path / "chroma.sqlite3") as db:
        return int(db.execute("SELECT COUNT(*) FROM embeddings_queue").fetchone()[0])


def test_every_collection_persists_every_sync_threshold_records_so_writes_read_back_little(
    tmp_path: Path,
) -> None:
    """At Chroma's default (1,000) each write re-read up to 999 unpersisted records, so an experience's
    one-record write cost more than twice what it does at SYNC_THRESHOLD (docs/self-evolution.md)."""
    from app.adapters.chroma_index import SYNC_THRESHOLD
    from app.adapters.chroma_lessons import ChromaLessonIndex

    client = make_client(path=tmp_path / "c")
    index = ChromaExperienceIndex(client, model_name="test-model", dimension=8)
    lessons = ChromaLessonIndex(client, model_name="test-model", dimension=8)
    collections = [index._collection, *lessons._collections.values()]
    assert {c.configuration_json["hnsw"]["sync_threshold"] for c in collections} == {SYNC_THRESHOLD}
    rng = np.random.default_rng(0)
    for i in range(25):  # 25 writes of 10, as reflections write: the log never holds more than a threshold
        exps = [Experience(id=f"exp_{i}_{j}", landmarks=["x"], instruction="go") for j in range(10)]
        index.upsert(exps, rng.standard_normal((10, 8)).astype(np.float32))
        assert _unpersisted(tmp_path / "c") <= 110  # at Chroma's default all 250 stay
    assert index.count() == 250


def test_a_collection_made_with_chromas_default_threshold_is_changed_on_open(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A store made before keeps its records and gets the threshold (Chroma applies it from the next process
    that opens the store); where Chroma refuses the change, the index still opens and works, with a warning."""
    from app.adapters.chroma_index import SYNC_THRESHOLD

    client = make_client(path=tmp_path / "c")
    name = collection_name("test-model")
    old = client.get_or_create_collection(
        name, embedding_function=None, configuration={"hnsw": {"space": "cosine"}}
    )
    old.add(ids=["e0"], embeddings=[[1.0] * 8], metadatas=[{"status": "active"}])
    assert old.configuration_json["hnsw"]["sync_threshold"] == 1000
    index = ChromaExperienceIndex(client, model_name="test-model", dimension=8)
    assert index._collection.configuration_json["hnsw"]["sync_threshold"] == SYNC_THRESHOLD
    assert index.ids() == ["e0"]
    reopened = make_client(path=tmp_path / "c").get_collection(name)
    assert reopened.configuration_json["hnsw"]["sync_threshold"] == SYNC_THRESHOLD

    class Refusing:  # a Chroma that will not change a collection's configuration (a server of another version)
        def __init__(self, inner: Any) -> None:
            self.inner = inner

        def __getattr__(self, attr: str) -> Any:
            return getattr(self.inner, attr)

        def modify(self, **_: Any) -> None:
            raise ValueError("configuration cannot be changed")

    class RefusingClient:
        def __init__(self, inner: Any) -> None:
            self.inner = inner

        def __getattr__(self, attr: str) -> Any:
            return getattr(self.inner, attr)

        def get_or_create_collection(self, *args: Any, **kwargs: Any) -> Any:
            return Refusing(self.inner.get_or_create_collection(*args, **kwargs))

    other = make_client(path=tmp_path / "d")
    other.get_or_create_collection(name, embedding_function=None, configuration={"hnsw": {"space": "cosine"}})
    with caplog.at_level("WARNING", logger="app.adapters.chroma_index"):
        kept = ChromaExperienceIndex(RefusingClient(other), model_name="test-model", dimension=8)
    assert "could not set" in caplog.text and name in caplog.text
    kept.upsert([Experience(id="e1", landmarks=["x"], instruction="go")], np.ones((1, 8), dtype=np.float32))
    assert kept.ids() == ["e1"]


def test_two_fleet_ids_never_share_a_collection() -> None:
    """Names used to be cut to fit Chroma's 63 characters before `--fleet`, so `b` and `x--b` met in one
    collection where the cut name held `--x` at the cut (one fleet's stop model and experience in the other's).
    A non-default fleet's name now ends in 16 hex of the SHA-256 of its id."""
    name = "n" * 57 + "--x" + "zzzz"
    assert legacy_fleet_collection(name, "b") == legacy_fleet_collection(name, "x--b")  # the old collision
    assert fleet_collection(name, "b") != fleet_collection(name, "x--b")
    assert fleet_collection(name, "b") == f"{name[:45]}--{fleet_tag('b')}" and len(fleet_tag("b")) == 16
    assert fleet_collection(name, "default") == name[:63]  # the default fleet keeps the names from before
    ids = [f"f{i}" for i in range(500)] + ["z" * 24, "a--b", "a-b"]
    assert len({fleet_collection(name, f) for f in ids}) == len(ids)


def test_a_fleets_collections_under_the_old_names_are_renamed_on_open_with_their_records(
    tmp_path: Path,
) -> None:
    from app.adapters.chroma_lessons import ChromaLessonIndex, lesson_collection_name
    from app.adapters.lesson_records import KINDS

    client = make_client(path=tmp_path / "c")
    old_exp = legacy_fleet_collection(collection_name("test-model"), "north")
    assert old_exp == "sevln-exp-test-model--north"
    before = client.get_or_create_collection(
        old_exp, embedding_function=None, metadata={"embedding_model": "m"}
    )
    before.add(ids=["e1", "e2"], embeddings=np.ones((2, 8), dtype=np.float32), metadatas=[{"v": 1}, {"v": 2}])
    old_lessons = {
        kind: legacy_fleet_collection(lesson_collection_name(kind, "test-model"), "north") for kind in KINDS
    }
    client.get_or_create_collection(old_lessons["stop"], embedding_function=None).add(
        ids=["s1"], embeddings=np.ones((1, 4), dtype=np.float32)
    )
    # a collection under the old name that says it is another fleet's is left alone
    south_old = legacy_fleet_collection(collection_name("test-model"), "south")
    client.get_or_create_collection(south_old, embedding_function=None, metadata={"fleet": "elsewhere"})

    index = ChromaExperienceIndex(client, model_name="test-model", dimension=8, fleet="north")
    names = {c.name for c in client.list_collections()}
    assert (
        old_exp not in names and index.name in names and index.name == collection_name("test-model", "north")
    )
    assert sorted(index.ids()) == ["e1", "e2"]
    assert client.get_collection(index.name).metadata["fleet"] == "north"
    lessons = ChromaLessonIndex(client, model_name="test-model", dimension=8, fleet="north")
    renamed = client.get_collection(lesson_collection_name("stop", "test-model", "north"))
    assert renamed.get()["ids"] == ["s1"] and old_lessons["stop"] not in {
        c.name for c in client.list_collections()
    }
    assert lessons._collections["stop"].count() == 1

    south = ChromaExperienceIndex(client, model_name="test-model", dimension=8, fleet="south")
    assert south.count() == 0 and south_old in {c.name for c in client.list_collections()}
    # new collections record their fleet; opening again changes nothing
    again = ChromaExperienceIndex(client, model_name="test-model", dimension=8, fleet="north")
    assert sorted(again.ids()) == ["e1", "e2"]
    assert client.get_collection(south.name).metadata["fleet"] == "south"
