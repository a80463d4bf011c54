"""Record first, index second, seen from the API: an index write that fails after the SQL commit loses nothing —
the change is saved, its outbox mark stays, and the next write (or start) brings the index in line."""

from __future__ import annotations

import json
from typing import Any

import httpx
import pytest

from app.core.experience import Experience
from app.core.ports import StoreUnavailable
from tests.service import AppFactory, error_of, resources_of, running

BODY: dict[str, Any] = {"landmarks": ["sofa", "lamp"], "instruction": "Walk past the sofa to the lamp."}


def _fail_index_writes(client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch, times: int) -> None:
    """The next `times` writes to the real index fail as an unreachable Chroma server does."""
    index = resources_of(client).index
    real = index.upsert
    left = [times]

    def upsert(experiences: Any, vectors: Any) -> None:
        if left[0] > 0:
            left[0] -= 1
            raise StoreUnavailable("the Chroma server cannot be reached (ConnectError: refused)")
        real(experiences, vectors)

    monkeypatch.setattr(index, "upsert", upsert)


async def test_a_create_whose_index_write_fails_is_saved_and_indexed_by_the_next_write(
    client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    experiences = resources_of(client).experiences
    _fail_index_writes(client, monkeypatch, 1)
    first = await client.post("/v1/experiences", json={**BODY, "id": "exp_first"})
    assert first.status_code == 201, first.text
    lag = await experiences.divergence()
    assert lag.missing == ["exp_first"] and lag.pending_marks == 1

    second = await client.post("/v1/experiences", json={**BODY, "id": "exp_second"})
    assert second.status_code == 201
    now = await experiences.divergence()
    assert now.consistent and now.pending_marks == 0 and now.indexed == 2
    hits = (await client.post("/v1/experiences/search", json={"landmarks": ["sofa", "lamp"]})).json()
    assert {h["experience"]["id"] for h in hits} == {"exp_first", "exp_second"}


async def test_an_import_whose_index_write_fails_stops_with_503_and_a_resend_finishes_it(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    lines = [{**BODY, "id": f"exp_i{i}", "instruction": f"Walk past the sofa to lamp {i}."} for i in range(6)]
    data = "".join(json.dumps(x) + "\n" for x in lines)
    first_half = "".join(json.dumps(x) + "\n" for x in lines[:3])
    async with running(app_factory(import_batch=2)) as client:
        experiences = resources_of(client).experiences
        assert (
            await client.post("/v1/experiences/import?keep_status=true", content=first_half)
        ).status_code == 200
        _fail_index_writes(client, monkeypatch, 1)
        resp = await client.post("/v1/experiences/import?keep_status=true", content=data)
        assert resp.status_code == 503 and error_of(resp) == "Unavailable"
        detail = resp.json()["detail"]
        assert (
            "The 4 lines before the import stopped were applied (created 1, updated 0, skipped 3)." in detail
        )
        assert "They are saved" in detail
        lag = await experiences.divergence()
        assert lag.missing == ["exp_i3"] and lag.pending_marks == 1

        again = await client.post("/v1/experiences/import?keep_status=true", content=data)
        assert again.json() == {"created": 2, "updated": 0, "skipped": 4}
        done = await experiences.divergence()
        assert done.consistent and done.indexed == 6 and done.pending_marks == 0


async def test_reindex_check_compares_the_lesson_index_too(client: httpx.AsyncClient) -> None:
    lesson = {"kind": "move", "goal": "Walk past the sofa", "step_index": 0, "right_text": "a sofa"}
    body = {**BODY, "id": "exp_taught", "lessons": [lesson, {**lesson, "goal": "Stop at the lamp"}]}
    assert (await client.post("/v1/experiences", json=body)).status_code == 201
    experiences = resources_of(client).experiences
    lessons = resources_of(client).retriever.lessons
    assert (await experiences.divergence()).consistent
    lessons.delete(["exp_taught"])  # the lesson index lost them: SQL still holds two
    found = await experiences.divergence()
    assert found.lessons_differ == ["exp_taught"] and not found.consistent and found.missing == []
    await experiences.reindex()
    assert (await experiences.divergence()).consistent
    patched = await client.patch("/v1/experiences/exp_taught", json={"status": "quarantined", "version": 1})
    assert patched.status_code == 200, patched.text
    exp = (await client.get("/v1/experiences/exp_taught")).json()
    assert exp["status"] == "quarantined"
    active_copy = Experience.model_validate({**exp, "status": "active"})
    lessons.upsert([active_copy], resources_of(client).retriever.lesson_vectors([active_copy]))
    found = await experiences.divergence()  # lessons of a quarantined experience left in the index
    assert found.lessons_differ == ["exp_taught"] and found.extra == []


async def test_option_judgments_posted_with_an_experience_are_indexed_and_rebuilt_by_reindex(
    client: httpx.AsyncClient,
) -> None:
    judged = {"kind": "option", "goal": "Walk past the sofa", "step_index": 0, "option_text": "a sofa"}
    wrong = await client.post(
        "/v1/experiences", json={**BODY, "id": "exp_judged", "lessons": [judged]}
    )  # an option judgment says whether it was the way
    assert wrong.status_code == 422 and "the_way" in wrong.text
    lessons = [
        {**judged, "verdict": "the_way"},
        {**judged, "option_text": "a lamp", "verdict": "not_the_way"},
    ]
    made = await client.post("/v1/experiences", json={**BODY, "id": "exp_judged", "lessons": lessons})
    assert made.status_code == 201, made.text
    retriever = resources_of(client).retriever
    embedder = retriever.embedder
    goal = embedder.embed(["Walk past the sofa"])[0]
    (hits,) = retriever.option_judgments(goal, embedder.embed(["a lamp"]), 2)
    assert [(h.experience_id, h.lesson.verdict) for h in hits] == [
        ("exp_judged", "not_the_way"),
        ("exp_judged", "the_way"),
    ]
    experiences = resources_of(client).experiences
    assert retriever.lessons is not None
    retriever.lessons.delete(["exp_judged"])
    assert (await experiences.divergence()).lessons_differ == ["exp_judged"]
    await experiences.reindex()
    assert (await experiences.divergence()).consistent
    assert len(retriever.option_judgments(goal, embedder.embed(["a lamp"]), 2)[0]) == 2


async def test_only_a_just_created_experience_is_written_fresh_and_an_edit_replaces_its_lessons(
    client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    lessons = resources_of(client).retriever.lessons
    real = lessons.upsert
    seen: list[tuple[list[str], bool]] = []

    def upsert(experiences: Any, vectors: Any, *, fresh: bool = False) -> None:
        seen.append(([e.id for e in experiences], fresh))
        real(experiences, vectors, fresh=fresh)

    monkeypatch.setattr(lessons, "upsert", upsert)
    lesson = {"kind": "move", "goal": "Walk past the sofa", "step_index": 0, "right_text": "a sofa"}
    made = await client.post("/v1/experiences", json={**BODY, "id": "exp_new", "lessons": [lesson]})
    assert made.status_code == 201, made.text
    assert seen == [(["exp_new"], True)]
    edited = [{**lesson, "right_text": "a grey sofa"}, {**lesson, "goal": "Stop at the lamp"}]
    patched = await client.patch("/v1/experiences/exp_new", json={"lessons": edited, "version": 1})
    assert patched.status_code == 200, patched.text
    assert seen[1:] == [(["exp_new"], False)]
    assert lessons.count() == 2  # the edit's two lessons, not the first one beside them
    assert (await resources_of(client).experiences.divergence()).consistent


async def test_reindex_check_reports_move_lessons_indexed_without_their_look_vectors(
    client: httpx.AsyncClient,
) -> None:
    """A store indexed before the look vectors were kept still answers, but `reindex --check` says which
    experiences a reindex would write anew, and after it they carry them."""
    lesson = {"kind": "move", "goal": "Walk past the sofa", "step_index": 0, "right_text": "a sofa"}
    made = await client.post("/v1/experiences", json={**BODY, "id": "exp_old", "lessons": [lesson]})
    assert made.status_code == 201, made.text
    experiences = resources_of(client).experiences
    retriever = resources_of(client).retriever
    assert (await experiences.divergence()).consistent
    exp = Experience.model_validate((await client.get("/v1/experiences/exp_old")).json())
    keys_only = [[v[: retriever.embedder.dimension] for v in vs] for vs in retriever.lesson_vectors([exp])]
    retriever.lessons.upsert([exp], keys_only)  # as an index written before eadfdd4 holds it
    assert retriever.lessons_for(["Walk past the sofa"], "move", 1)[0][0].looks is None
    found = await experiences.divergence()
    assert found.lessons_differ == ["exp_old"] and not found.consistent
    await experiences.reindex()
    assert (await experiences.divergence()).consistent
    retriever.forget_lessons()
    assert retriever.lessons_for(["Walk past the sofa"], "move", 1)[0][0].looks is not None
