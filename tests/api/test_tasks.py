"""Server-held tasks: an admin registers the truth a session is scored against; a session that names a task is
scored by the server against it at finish (and only that is `server_scored`)."""

from __future__ import annotations

import httpx
import pytest

from app.core.navgraph import NavigationGraph
from tests import house
from tests.service import AppFactory, error_of, running, wait_job

ROBOT = "robot-key-of-fleet-alpha-0123456789"
ADMIN = "admin-key-of-fleet-alpha-0123456789"
BETA_ADMIN = "admin-key-of-fleet-beta-01234567890"
KEYS = f"{ROBOT}:robot@alpha,{ADMIN}:admin@alpha,{BETA_ADMIN}:admin@beta"
TASK = {"instruction": house.INSTRUCTION, "environment_id": "home", "reference_path": house.REFERENCE}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


async def _walk(client: httpx.AsyncClient, sid: str, path: list[str], key: str) -> None:
    """Step along `path` (whatever the agent decides, the robot reports standing where the path says)."""
    for i, vp in enumerate(path):
        resp = await client.post(
            f"/v1/sessions/{sid}/steps",
            json={"step_index": i, "observation": house.observation(vp)},
            headers=auth(key),
        )
        assert resp.status_code in (200, 409), resp.text
        if resp.status_code == 409 or resp.json()["done"]:
            return


@pytest.fixture
async def keyed(app_factory: AppFactory) -> httpx.AsyncClient:
    async with running(app_factory(api_keys=KEYS)) as client:
        yield client


async def test_an_admin_registers_a_task_pinned_to_the_environment_version(keyed: httpx.AsyncClient) -> None:
    assert (
        await keyed.put("/v1/environments/home", json=house.environment(), headers=auth(ADMIN))
    ).status_code == 201
    created = await keyed.put("/v1/tasks/t1", json=TASK, headers=auth(ADMIN))
    assert created.status_code == 201, created.text
    body = created.json()
    assert body["environment_version"] == 1 and body["goal"] == "kitchen"
    assert body["reference_path"] == house.REFERENCE
    again = await keyed.put(
        "/v1/tasks/t1", json={**TASK, "instruction": "Go to the kitchen."}, headers=auth(ADMIN)
    )
    assert again.status_code == 200 and again.json()["instruction"] == "Go to the kitchen."
    # robots read tasks (to know what to run) but never write them
    assert (await keyed.get("/v1/tasks/t1", headers=auth(ROBOT))).json()[
        "instruction"
    ] == "Go to the kitchen."
    refused = await keyed.put("/v1/tasks/t2", json=TASK, headers=auth(ROBOT))
    assert refused.status_code == 403 and error_of(refused) == "Forbidden"
    assert (await keyed.get("/v1/tasks/t2", headers=auth(ADMIN))).status_code == 404  # nothing was written
    # another fleet sees no such task and may not delete it
    assert (await keyed.get("/v1/tasks/t1", headers=auth(BETA_ADMIN))).status_code == 404
    assert (await keyed.delete("/v1/tasks/t1", headers=auth(BETA_ADMIN))).status_code == 404
    listed = (await keyed.get("/v1/tasks", headers=auth(ROBOT))).json()
    assert [t["id"] for t in listed["items"]] == ["t1"]
    assert (await keyed.delete("/v1/tasks/t1", headers=auth(ADMIN))).status_code == 204
    assert (await keyed.get("/v1/tasks/t1", headers=auth(ADMIN))).status_code == 404


async def test_a_task_needs_an_environment_an_admin_registered(keyed: httpx.AsyncClient) -> None:
    """A graph a robot registered is the robot's word: no task (no server truth) may rest on it."""
    assert (
        await keyed.put("/v1/environments/home", json=house.environment(), headers=auth(ROBOT))
    ).status_code == 201
    refused = await keyed.put("/v1/tasks/t1", json=TASK, headers=auth(ADMIN))
    assert refused.status_code == 409 and "registered by a robot" in refused.json()["detail"]
    missing = await keyed.put("/v1/tasks/t1", json={**TASK, "environment_id": "nowhere"}, headers=auth(ADMIN))
    assert missing.status_code == 404
    # the robot sending its graph again changes nothing; the admin sending it vouches for it: a new version
    again = await keyed.put("/v1/environments/home", json=house.environment(), headers=auth(ROBOT))
    assert again.status_code == 200 and again.json()["version"] == 1
    vouched = await keyed.put("/v1/environments/home", json=house.environment(), headers=auth(ADMIN))
    assert vouched.status_code == 200 and vouched.json()["version"] == 2
    task = await keyed.put("/v1/tasks/t1", json=TASK, headers=auth(ADMIN))
    assert task.status_code == 201 and task.json()["environment_version"] == 2
    twice = await keyed.put("/v1/environments/home", json=house.environment(), headers=auth(ADMIN))
    assert twice.json()["version"] == 2  # the admin's own graph again: nothing new


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"reference_path": ["hall0", "attic"]}, "not in environment home"),
        ({"reference_path": None, "goal": None}, "reference_path or a goal"),
        ({"goal": "sofa"}, "last place"),
        ({"reference_path": ["p"] * 65}, "at most 64"),
    ],
)
async def test_a_bad_task_is_a_422_with_a_sentence(
    client: httpx.AsyncClient, change: dict, words: str
) -> None:
    await client.put("/v1/environments/home", json=house.environment())
    resp = await client.put("/v1/tasks/t1", json={**TASK, **change})
    assert resp.status_code == 422 and words in resp.text, resp.text
    assert (await client.get("/v1/tasks/t1")).status_code == 404


async def test_a_task_session_is_scored_by_the_server_and_its_experience_lands_active(
    client: httpx.AsyncClient,
) -> None:
    await client.put("/v1/environments/home", json=house.environment())
    assert (await client.put("/v1/tasks/t1", json=TASK)).status_code == 201
    session = (await client.post("/v1/sessions", json={"task_id": "t1"})).json()
    assert session["instruction"] == house.INSTRUCTION and session["environment_id"] == "home"
    assert session["task_id"] == "t1" and session["environment_version"] == 1
    await _walk(client, session["id"], ["hall0", "hall1", "living"], "open")
    # a robot's reference path (here: one that would make its walk a success) is ignored for a task session
    fin = await client.post(
        f"/v1/sessions/{session['id']}/finish", json={"reference_path": ["hall0", "living"]}
    )
    assert fin.status_code == 202, fin.text
    metrics = fin.json()["metrics"]
    seen = (await client.get(f"/v1/sessions/{session['id']}/map")).json()
    last = seen["decisions"][-1]["action"]
    end = last["viewpoint_id"] if last["type"] == "move" else seen["trajectory"][-1]
    graph = NavigationGraph(house.POSITIONS, house.EDGES)
    assert metrics["ne"] == pytest.approx(graph.distance(end, "kitchen"))  # to the task's goal
    assert metrics["sr"] == 0.0
    stored = (await client.get(f"/v1/sessions/{session['id']}")).json()
    assert stored["metrics"] == metrics
    job = await wait_job(client, fin.json()["reflection_job"]["id"])
    (exp_id,) = job["result"]["experience_ids"]
    exp = (await client.get(f"/v1/experiences/{exp_id}")).json()
    assert exp["metadata"]["provenance"]["outcome"] == "server_scored" and exp["status"] == "active"


async def test_a_goal_only_task_is_scored_on_the_shortest_path_from_the_start(
    client: httpx.AsyncClient,
) -> None:
    await client.put("/v1/environments/home", json=house.environment())
    task = {"instruction": house.INSTRUCTION, "environment_id": "home", "goal": "kitchen"}
    assert (await client.put("/v1/tasks/g1", json=task)).status_code == 201
    session = (await client.post("/v1/sessions", json={"task_id": "g1"})).json()
    await _walk(client, session["id"], ["hall1", "door", "kitchen"], "open")
    fin = (await client.post(f"/v1/sessions/{session['id']}/finish")).json()
    seen = (await client.get(f"/v1/sessions/{session['id']}/map")).json()
    last = seen["decisions"][-1]["action"]
    end = last["viewpoint_id"] if last["type"] == "move" else seen["trajectory"][-1]
    graph = NavigationGraph(house.POSITIONS, house.EDGES)
    assert fin["metrics"]["ne"] == pytest.approx(graph.distance(end, "kitchen"))
    # the reference is the shortest path from where the robot started (hall1 → door → kitchen, 6 m)
    assert fin["metrics"]["ndtw"] > 0.0 and 0.0 <= fin["metrics"]["spl"] <= 1.0
    stored = (await client.get(f"/v1/sessions/{session['id']}")).json()
    assert stored["metrics"] == fin["metrics"]


async def test_a_session_must_agree_with_its_task(client: httpx.AsyncClient) -> None:
    await client.put("/v1/environments/home", json=house.environment())
    await client.put("/v1/tasks/t1", json=TASK)
    other = await client.post("/v1/sessions", json={"task_id": "t1", "instruction": "Go to the bathroom."})
    assert other.status_code == 422 and "differs" in other.json()["detail"]
    elsewhere = await client.post("/v1/sessions", json={"task_id": "t1", "environment_id": "office"})
    assert elsewhere.status_code == 422
    assert (await client.post("/v1/sessions", json={"task_id": "nope"})).status_code == 404
    assert (await client.post("/v1/sessions", json={"environment_id": "home"})).status_code == 422
    listed = (await client.get("/v1/sessions")).json()
    assert listed["items"] == []  # nothing refused was created
