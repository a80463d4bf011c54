"""Sessions over HTTP: a whole episode on the synthetic world, idempotent steps, and every error path."""

from __future__ import annotations

import asyncio
import json

import httpx
from sqlalchemy import func, select

from app.core.metrics import OutcomeEvaluator
from app.db.models import EventRow, StepRow
from app.sim.synthetic import SyntheticWorld
from tests import house
from tests.robot import drive, register
from tests.service import error_of, resources_of, running

WORLD = SyntheticWorld(seed=3, houses=2)


async def _start(client: httpx.AsyncClient, **extra: object) -> str:
    resp = await client.put("/v1/environments/house", json=house.environment())
    assert resp.status_code in (200, 201)
    body = {"instruction": house.INSTRUCTION, "environment_id": "house", **extra}
    resp = await client.post("/v1/sessions", json=body)
    assert resp.status_code == 201, resp.text
    return resp.json()["id"]


def _step(index: int, vp: str = "hall0", heading: float = 0.0) -> dict:
    return {"step_index": index, "observation": house.observation(vp, heading)}


async def test_whole_episode_on_synthetic_world(client: httpx.AsyncClient) -> None:
    episode = WORLD.episodes("synthetic:test", limit=1)[0]
    await register(client, WORLD, episode.scan)
    session, steps, walked = await drive(client, WORLD, episode)

    assert session["status"] == "active" and session["landmarks"]
    assert session["config"] == {
        "policy": "builtin",
        "shots": 2,
        "cot": True,
        "reflection": True,
        "max_steps": 15,
        "exclude": None,
        "look_past_stop": 0,
    }
    assert [s["step_index"] for s in steps] == list(range(len(steps)))
    assert steps[-1]["done"] and all(not s["done"] for s in steps[:-1])
    for s in steps:
        assert set(s["server_timing"]) >= {"total_ms", "llm_ms", "retrieval_ms"}
        assert s["thinking"] and s["planning"]

    got = (await client.get(f"/v1/sessions/{session['id']}")).json()
    assert got["status"] == "stopped" and got["step_count"] == len(steps)

    vmap = (await client.get(f"/v1/sessions/{session['id']}/map")).json()
    assert vmap["trajectory"] == walked
    assert [d["step_index"] for d in vmap["decisions"]] == list(range(len(steps)))
    assert [d["action"] for d in vmap["decisions"]] == [s["action"] for s in steps]
    visited = {n["id"] for n in vmap["nodes"] if n["visited"]}
    assert visited == set(walked[: len(steps)])
    assert all(len(edge) == 2 for edge in vmap["edges"])

    resp = await client.post(f"/v1/sessions/{session['id']}/finish", json={"reference_path": episode.path})
    assert resp.status_code == 202, resp.text
    fin = resp.json()
    expected = OutcomeEvaluator(WORLD.graph(episode.scan)).evaluate(walked, episode.path).as_dict()
    assert fin["status"] == "finished" and fin["session_id"] == session["id"]
    assert fin["metrics"] == expected
    # "running" when the embedded worker was idle and took the job in finish's own transaction
    assert fin["reflection_job"]["status"] in ("queued", "running")


async def test_step_retry_returns_stored_decision_and_other_indexes_conflict(
    client: httpx.AsyncClient,
) -> None:
    sid = await _start(client)
    first = await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    assert first.status_code == 200
    again = await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    assert again.status_code == 200 and again.json() == first.json()

    ahead = await client.post(f"/v1/sessions/{sid}/steps", json=_step(2))
    assert ahead.status_code == 409 and error_of(ahead) == "StepOutOfOrder"
    nxt = first.json()["action"]["viewpoint_id"]
    second = await client.post(
        f"/v1/sessions/{sid}/steps", json=_step(1, nxt, house.heading_after("hall0", nxt))
    )
    assert second.status_code == 200
    behind = await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    assert behind.status_code == 409 and error_of(behind) == "StepOutOfOrder"
    assert (await client.get(f"/v1/sessions/{sid}")).json()["step_count"] == 2


async def test_concurrent_posts_of_one_step_make_one_decision(client: httpx.AsyncClient) -> None:
    sid = await _start(client)
    results = await asyncio.gather(
        *(client.post(f"/v1/sessions/{sid}/steps", json=_step(0)) for _ in range(4))
    )
    assert all(r.status_code == 200 for r in results)
    assert len({json.dumps(r.json(), sort_keys=True) for r in results}) == 1
    resources = resources_of(client)
    async with resources.db() as db:
        steps = (await db.execute(select(func.count()).select_from(StepRow))).scalar_one()
        decided = (
            await db.execute(
                select(func.count()).select_from(EventRow).where(EventRow.type == "step.decided")
            )
        ).scalar_one()
    assert steps == 1 and decided == 1


async def test_stop_ends_session_and_further_steps_conflict(client: httpx.AsyncClient) -> None:
    sid = await _start(client, config={"max_steps": 1})
    resp = await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    assert resp.status_code == 200 and resp.json()["done"] is True
    assert (await client.get(f"/v1/sessions/{sid}")).json()["status"] == "stopped"
    after = await client.post(f"/v1/sessions/{sid}/steps", json=_step(1, "hall1"))
    assert after.status_code == 409 and error_of(after) == "SessionNotActive"
    assert (await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))).json() == resp.json()


async def test_finish_twice_conflicts_and_finished_session_takes_no_steps(client: httpx.AsyncClient) -> None:
    sid = await _start(client)
    resp = await client.post(f"/v1/sessions/{sid}/finish", json={"feedback": {"success": False}})
    assert resp.status_code == 202 and resp.json()["metrics"] is None
    twice = await client.post(f"/v1/sessions/{sid}/finish", json={})
    assert twice.status_code == 409 and error_of(twice) == "AlreadyFinished"
    step = await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    assert step.status_code == 409 and error_of(step) == "SessionNotActive"
    assert (await client.get(f"/v1/sessions/{sid}")).json()["status"] == "finished"


async def test_finish_with_unknown_reference_viewpoint_is_rejected(client: httpx.AsyncClient) -> None:
    sid = await _start(client)
    await client.post(f"/v1/sessions/{sid}/steps", json=_step(0))
    resp = await client.post(f"/v1/sessions/{sid}/finish", json={"reference_path": ["hall0", "attic"]})
    assert resp.status_code == 422 and "attic" in resp.json()["detail"]
    assert (await client.get(f"/v1/sessions/{sid}")).json()["status"] == "active"


async def test_finish_scores_against_the_environment_as_it_is_now(client: httpx.AsyncClient) -> None:
    """Graphs are cached per environment version: a PUT that replaces the graph is used by the next finish."""
    first = await _start(client)
    await client.post(f"/v1/sessions/{first}/steps", json=_step(0))
    resp = await client.post(f"/v1/sessions/{first}/finish", json={"reference_path": house.REFERENCE})
    assert resp.status_code == 202 and resp.json()["metrics"] is not None
    second = await _start(client)  # _start PUTs the same graph again: a new version, same distances
    wire = house.environment()
    wire["nodes"] = [n for n in wire["nodes"] if n["id"] != "kitchen"]
    wire["edges"] = [e for e in wire["edges"] if "kitchen" not in e]
    assert (await client.put("/v1/environments/house", json=wire)).status_code == 200
    await client.post(f"/v1/sessions/{second}/steps", json=_step(0))
    resp = await client.post(f"/v1/sessions/{second}/finish", json={"reference_path": house.REFERENCE})
    assert resp.status_code == 422 and "kitchen" in resp.json()["detail"]


async def test_validation_errors_are_422_with_a_sentence(client: httpx.AsyncClient) -> None:
    empty = await client.post("/v1/sessions", json={"instruction": "   "})
    assert empty.status_code == 422 and error_of(empty) == "ValidationError"
    assert "instruction" in empty.json()["detail"]
    long = await client.post("/v1/sessions", json={"instruction": "go " * 3000})
    assert long.status_code == 422 and error_of(long) == "ValidationError"
    llm = await client.post(
        "/v1/sessions", json={"instruction": "go to the kitchen", "config": {"policy": "llm"}}
    )
    assert llm.status_code == 422 and error_of(llm) == "PolicyUnavailable"
    assert "no LLM is configured" in llm.json()["detail"]
    shots = await client.post("/v1/sessions", json={"instruction": "go", "config": {"shots": 11}})
    assert shots.status_code == 422

    sid = await _start(client)
    url = f"/v1/sessions/{sid}/steps"
    nan = json.dumps(_step(0)).replace('"heading": 0.0', '"heading": NaN', 1)
    resp = await client.post(url, content=nan, headers={"content-type": "application/json"})
    assert resp.status_code == 422 and "finite" in resp.json()["detail"]

    big = _step(0)
    big["observation"]["views"][0]["image"] = "A" * 2_000_001
    resp = await client.post(url, json=big)
    assert resp.status_code == 422 and "image" in resp.json()["detail"]  # the deployment's limit
    huge = _step(0)
    huge["observation"]["candidates"][0]["image"] = "A" * 8_000_001
    resp = await client.post(url, json=huge)  # the schema's own limit, whatever the deployment allows
    assert resp.status_code == 422 and "image" in resp.json()["detail"]
    assert openapi_max_image() == 8_000_000

    wordy = _step(0)
    wordy["observation"]["description"] = "x" * 5000
    resp = await client.post(url, json=wordy)
    assert resp.status_code == 422 and "description" in resp.json()["detail"]

    dup = _step(0)
    dup["observation"]["candidates"].append(dict(dup["observation"]["candidates"][0]))
    resp = await client.post(url, json=dup)
    assert resp.status_code == 422 and "twice" in resp.json()["detail"]

    resp = await client.post(url, json={"step_index": 0})
    assert resp.status_code == 422 and "observation" in resp.json()["detail"]
    assert (await client.get(f"/v1/sessions/{sid}")).json()["step_count"] == 0


async def test_unknown_ids_are_404(client: httpx.AsyncClient) -> None:
    for method, url in [
        ("GET", "/v1/sessions/nope"),
        ("GET", "/v1/sessions/nope/map"),
        ("POST", "/v1/sessions/nope/finish"),
        ("GET", "/v1/jobs/nope"),
        ("GET", "/v1/environments/nope"),
        ("GET", "/v1/experiences/nope"),
        ("GET", "/v1/nothing-here"),
    ]:
        resp = await client.request(method, url, json={} if method == "POST" else None)
        assert resp.status_code == 404, (url, resp.text)
        assert error_of(resp) == "NotFound"
    resp = await client.post("/v1/sessions/nope/steps", json=_step(0))
    assert resp.status_code == 404


async def test_list_sessions_filters_and_pages(client: httpx.AsyncClient) -> None:
    ids = [await _start(client) for _ in range(5)]
    await client.post(f"/v1/sessions/{ids[0]}/finish", json={})
    seen: list[str] = []
    cursor = None
    while True:
        params = {"limit": 2, **({"cursor": cursor} if cursor else {})}
        page = (await client.get("/v1/sessions", params=params)).json()
        assert len(page["items"]) <= 2
        seen += [s["id"] for s in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == ids
    active = (await client.get("/v1/sessions", params={"status": "active"})).json()["items"]
    assert [s["id"] for s in active] == ids[1:]
    bad = await client.get("/v1/sessions", params={"cursor": "garbage!"})
    assert bad.status_code == 422 and error_of(bad) == "ValidationError"


async def test_environment_put_get_and_invalid_graph(client: httpx.AsyncClient) -> None:
    first = await client.put("/v1/environments/house", json=house.environment())
    assert first.status_code == 201 and first.json()["node_count"] == len(house.POSITIONS)
    again = await client.put("/v1/environments/house", json=house.environment())
    assert again.status_code == 200
    got = (await client.get("/v1/environments/house")).json()
    assert got["edges"] == [list(e) for e in house.EDGES]
    bad = house.environment()
    bad["edges"].append(["hall0", "garage"])
    resp = await client.put("/v1/environments/house", json=bad)
    assert resp.status_code == 422 and "garage" in resp.json()["detail"]
    nan = json.dumps(house.environment()).replace("1.5", "NaN", 1)
    resp = await client.put("/v1/environments/h2", content=nan, headers={"content-type": "application/json"})
    assert resp.status_code == 422


async def test_steps_alternating_between_two_api_processes_stay_consistent(
    app_factory, var_dir, sql_url_for
) -> None:
    """Two app instances on one database (two API processes behind a balancer). Each keeps the state of the
    steps it decided in memory; a step decided by the other must never be answered from that stale copy."""
    url = sql_url_for(var_dir) or f"sqlite+aiosqlite:///{(var_dir / 'sevln.db').resolve()}"
    app_a = app_factory(database_url=url, chroma_path=var_dir / "chroma-a")
    app_b = app_factory(database_url=url, chroma_path=var_dir / "chroma-b")
    async with running(app_a) as a, running(app_b) as b:
        sid = await _start(a)
        first = (await a.post(f"/v1/sessions/{sid}/steps", json=_step(0))).json()
        nxt = first["action"]["viewpoint_id"]
        body1 = _step(1, nxt, house.heading_after("hall0", nxt))
        second = await b.post(f"/v1/sessions/{sid}/steps", json=body1)  # B decides step 1
        assert second.status_code == 200
        replay = await a.post(f"/v1/sessions/{sid}/steps", json=body1)  # A's memory says step 1 is next
        assert replay.status_code == 200 and replay.json() == second.json()
        stale = await a.post(f"/v1/sessions/{sid}/steps", json=_step(0))
        assert stale.status_code == 409 and error_of(stale) == "StepOutOfOrder"
        fin = await b.post(f"/v1/sessions/{sid}/finish", json={})
        assert fin.status_code == 202
        after = await a.post(f"/v1/sessions/{sid}/steps", json=_step(2))
        assert after.status_code == 409 and error_of(after) == "SessionNotActive"
        resources = resources_of(a)
        async with resources.db() as db:
            rows = (await db.execute(select(StepRow.step_index).where(StepRow.session_id == sid))).all()
        assert sorted(r[0] for r in rows) == [0, 1]


def openapi_max_image() -> int:
    """The image length limit the published schema states for a candidate."""
    import json as _json
    from pathlib import Path

    spec = _json.loads((Path(__file__).resolve().parents[2] / "openapi" / "openapi.json").read_text())
    image = spec["components"]["schemas"]["Candidate"]["properties"]["image"]
    return max(int(alt.get("maxLength", 0)) for alt in image.get("anyOf", [image]))


async def test_a_sessions_lessons_are_fetched_when_it_starts_and_not_at_each_step(
    client: httpx.AsyncClient,
) -> None:
    resources = resources_of(client)
    asked: list[tuple[str, ...]] = []
    real = resources.retriever.lessons_for

    def counting(goals, kind, k, exclude=None):  # type: ignore[no-untyped-def]
        asked.append(tuple(goals))
        return real(goals, kind, k, exclude)

    resources.retriever.lessons_for = counting
    sid = await _start(client)
    assert len(asked) == 2  # move lessons for the sub-instructions, stop lessons for the final target
    for index in range(3):
        resp = await client.post(f"/v1/sessions/{sid}/steps", json=_step(index))
        assert resp.status_code == 200, resp.text
        if resp.json()["done"]:
            break
    assert len(asked) == 2
