"""The walk past the stop: a session on a task with `config.look_past_stop` is asked, at its stop, to walk on a
few places for learning (`walk_on`); the places it walks to are judged at the finish, and a robot may decline."""

from __future__ import annotations

import asyncio
from typing import Any

import httpx
import pytest

from tests import house
from tests.service import AppFactory, error_of, resources_of, running, wait_job

ROBOT = "robot-key-of-fleet-alpha-0123456789"
OTHER_ROBOT = "other-robot-of-fleet-alpha-0123456"
ADMIN = "admin-key-of-fleet-alpha-0123456789"
BETA_ROBOT = "robot-key-of-fleet-beta-01234567890"
KEYS = f"{ROBOT}:robot@alpha,{OTHER_ROBOT}:robot@alpha,{ADMIN}:admin@alpha,{BETA_ROBOT}:robot@beta"
TASK = {"instruction": house.INSTRUCTION, "environment_id": "home", "reference_path": house.REFERENCE}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
async def keyed(app_factory: AppFactory) -> httpx.AsyncClient:
    async with running(app_factory(api_keys=KEYS)) as client:
        assert (
            await client.put("/v1/environments/home", json=house.environment(), headers=auth(ADMIN))
        ).status_code == 201
        assert (await client.put("/v1/tasks/t1", json=TASK, headers=auth(ADMIN))).status_code == 201
        yield client


async def _session(client: httpx.AsyncClient, **config: Any) -> str:
    resp = await client.post("/v1/sessions", json={"task_id": "t1", "config": config}, headers=auth(ROBOT))
    assert resp.status_code == 201, resp.text
    return str(resp.json()["id"])


async def _drive(client: httpx.AsyncClient, sid: str) -> tuple[str, float, dict[str, Any]]:
    """Step as told from the hall until done: (where it stopped, the heading there, the stopping answer)."""
    here, heading = "hall0", 0.0
    for index in range(16):
        resp = await client.post(
            f"/v1/sessions/{sid}/steps",
            json={"step_index": index, "observation": house.observation(here, heading)},
            headers=auth(ROBOT),
        )
        assert resp.status_code == 200, resp.text
        step = resp.json()
        if step["action"]["type"] == "move":
            nxt = step["action"]["viewpoint_id"]
            here, heading = nxt, house.heading_after(here, nxt)
        if step["done"]:
            return here, heading, step
    raise AssertionError("the session never stopped")


async def _walk_on(
    client: httpx.AsyncClient, sid: str, place: int, at: str, key: str = ROBOT, heading: float = 0.0
) -> httpx.Response:
    return await client.post(
        f"/v1/sessions/{sid}/walk-on",
        json={"place": place, "observation": house.observation(at, heading)},
        headers=auth(key),
    )


async def _stop_state_judgments(client: httpx.AsyncClient, sid: str) -> list[dict[str, Any]]:
    fin = await client.post(f"/v1/sessions/{sid}/finish", json={}, headers=auth(ROBOT))
    assert fin.status_code == 202, fin.text
    job = await wait_job(client, fin.json()["reflection_job"]["id"], headers=auth(ROBOT))
    assert job["status"] == "done", job
    (exp_id,) = job["result"]["experience_ids"]
    exp = (await client.get(f"/v1/experiences/{exp_id}", headers=auth(ADMIN))).json()
    assert exp["metadata"]["provenance"]["outcome"] == "server_scored"
    return [lesson for lesson in exp["lessons"] if lesson["kind"] == "stop_state"]


async def test_a_robot_that_walks_on_past_its_stop_feeds_judgments_of_those_places(
    keyed: httpx.AsyncClient,
) -> None:
    declined = await _session(keyed, look_past_stop=2)
    stopped_at, _, stop = await _drive(keyed, declined)
    assert stop["action"] == {"type": "stop"} and stop["walk_on"]["place"] == 1
    without = await _stop_state_judgments(keyed, declined)  # a robot may decline: it just finishes

    sid = await _session(keyed, look_past_stop=2)
    here, heading, stop = await _drive(keyed, sid)
    assert here == stopped_at
    asked = stop["walk_on"]
    assert asked["places_left"] == 2
    assert asked["viewpoint_id"] in house.neighbours(here)  # one of the options it stopped among
    walked: list[str] = []
    while asked is not None:
        heading = house.heading_after(here, asked["viewpoint_id"])
        here = asked["viewpoint_id"]
        walked.append(here)
        resp = await _walk_on(keyed, sid, asked["place"], here, heading=heading)
        assert resp.status_code == 200, resp.text
        answer = resp.json()
        assert answer["place"] == len(walked)
        again = await _walk_on(keyed, sid, asked["place"], here, heading=heading)
        assert again.json() == answer  # a re-sent place is answered as before, not walked twice
        asked = answer["walk_on"]
    assert len(walked) == 2
    over = await _walk_on(keyed, sid, 3, here)
    assert over.status_code == 409 and error_of(over) == "SessionNotActive"
    steps = (await keyed.get(f"/v1/sessions/{sid}", headers=auth(ROBOT))).json()["step_count"]
    assert steps == stop["step_index"] + 1  # the walk adds no step to the episode
    with_walk = await _stop_state_judgments(keyed, sid)
    # Each place past the stop is one more judged stop state, at a step index past the stop's.
    assert len(with_walk) == len(without) + 2
    beyond = sorted(lesson["step_index"] for lesson in with_walk)[-2:]
    assert beyond == [stop["step_index"] + 1, stop["step_index"] + 2]
    # ... and the episode's trajectory and metrics stay those of its stop.
    finished = (await keyed.get(f"/v1/sessions/{sid}/map", headers=auth(ROBOT))).json()
    assert finished["trajectory"][-1] == stopped_at
    metrics = [
        (await keyed.get(f"/v1/sessions/{s}", headers=auth(ROBOT))).json()["metrics"] for s in (sid, declined)
    ]
    assert metrics[0] == metrics[1] and metrics[0]["sr"] == metrics[1]["sr"]
    assert (await _walk_on(keyed, sid, 1, walked[0])).status_code == 409  # finished: the walk is over


async def test_the_walk_takes_its_places_in_order_and_only_where_it_asked(keyed: httpx.AsyncClient) -> None:
    sid = await _session(keyed, look_past_stop=2)
    _, _, stop = await _drive(keyed, sid)
    asked = stop["walk_on"]
    ahead = await _walk_on(keyed, sid, 2, asked["viewpoint_id"])
    assert ahead.status_code == 409 and error_of(ahead) == "StepOutOfOrder"
    elsewhere = next(vp for vp in house.POSITIONS if vp != asked["viewpoint_id"])
    wrong = await _walk_on(keyed, sid, 1, elsewhere)
    assert wrong.status_code == 422 and asked["viewpoint_id"] in wrong.json()["detail"]
    assert (await _walk_on(keyed, sid, 1, asked["viewpoint_id"])).status_code == 200


async def test_only_the_sessions_key_walks_it_on(keyed: httpx.AsyncClient) -> None:
    sid = await _session(keyed, look_past_stop=1)
    _, _, stop = await _drive(keyed, sid)
    at = stop["walk_on"]["viewpoint_id"]
    other = await _walk_on(keyed, sid, 1, at, key=OTHER_ROBOT)
    assert other.status_code == 403 and error_of(other) == "Forbidden"
    beta = await _walk_on(keyed, sid, 1, at, key=BETA_ROBOT)
    assert beta.status_code == 404  # another fleet's session does not exist for it
    keyless = await keyed.post(f"/v1/sessions/{sid}/walk-on", json={"place": 1})
    assert keyless.status_code == 401
    assert (await _walk_on(keyed, sid, 1, at, key=ADMIN)).status_code == 200  # the fleet's admin may


async def test_a_walk_is_asked_only_of_a_task_session_that_requested_it(keyed: httpx.AsyncClient) -> None:
    untasked = await keyed.post(
        "/v1/sessions",
        json={"instruction": house.INSTRUCTION, "environment_id": "home", "config": {"look_past_stop": 2}},
        headers=auth(ROBOT),
    )
    assert untasked.status_code == 422 and "task" in untasked.json()["detail"]
    no_reflection = await keyed.post(
        "/v1/sessions",
        json={"task_id": "t1", "config": {"look_past_stop": 2, "reflection": False}},
        headers=auth(ROBOT),
    )
    assert no_reflection.status_code == 422
    too_far = await keyed.post(
        "/v1/sessions", json={"task_id": "t1", "config": {"look_past_stop": 9}}, headers=auth(ROBOT)
    )
    assert too_far.status_code == 422
    plain = await _session(keyed)
    here, _, stop = await _drive(keyed, plain)
    assert stop["walk_on"] is None
    refused = await _walk_on(keyed, plain, 1, house.neighbours(here)[0])
    assert refused.status_code == 409 and "no walk past its stop" in refused.json()["detail"]


async def test_two_processes_answering_one_place_give_the_same_answer(
    keyed: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without the per-process session lock (as two API processes are), the same place sent twice at once is
    walked once: the later writer sees the walk moved on and answers with what the first stored."""
    sid = await _session(keyed, look_past_stop=2)
    _, _, stop = await _drive(keyed, sid)
    at = stop["walk_on"]["viewpoint_id"]
    service = resources_of(keyed).sessions
    monkeypatch.setattr(service, "_lock", lambda session_id: asyncio.Lock())
    first, second = await asyncio.gather(_walk_on(keyed, sid, 1, at), _walk_on(keyed, sid, 1, at))
    assert first.status_code == second.status_code == 200, (first.text, second.text)
    assert first.json() == second.json()
    assert (await _walk_on(keyed, sid, 1, at)).json() == first.json()
