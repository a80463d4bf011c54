"""Who may do what, in which fleet: every operation of openapi/openapi.json, called by every role of the
resource's own fleet, by every role of another fleet, by an operator and without a key.

The roles an operation admits come from the contract itself (`x-roles`), so a new operation is covered the day
it is added (and fails here until it has an example request below)."""

from __future__ import annotations

import itertools
import json
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests import house
from tests.service import AppFactory, running, strong_key, wait_job

OPENAPI = json.loads((Path(__file__).parents[2] / "openapi" / "openapi.json").read_text())
KEYS = {
    "robot": strong_key("alpha-robot"),
    "viewer": strong_key("alpha-viewer"),
    "admin": strong_key("alpha-admin"),
    "operator": strong_key("the-operator"),
}
OTHER = {
    "robot": strong_key("beta-robot"),
    "viewer": strong_key("beta-viewer"),
    "admin": strong_key("beta-admin"),
}
BOOTSTRAP = ",".join(
    [f"{KEYS[r]}:{r}@alpha" for r in ("robot", "viewer", "admin")]
    + [f"{OTHER[r]}:{r}@beta" for r in ("robot", "viewer", "admin")]
    + [f"{KEYS['operator']}:operator"]
)
PUBLIC = {"/healthz", "/readyz", "/metrics"}
BODYLESS = {"finish_session", "rotate_key"}  # POSTs whose body is optional or none
_ids = itertools.count(1)


def auth(key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"} if key else {}


class AlphaFleet:
    """Fresh resources of fleet `alpha`, made by its own robot and admin."""

    def __init__(self, client: httpx.AsyncClient) -> None:
        self.client = client
        self.ids: set[str] = {'"alpha"'}  # what must never appear in another fleet's answers

    async def _post(self, url: str, body: Any, key: str) -> dict[str, Any]:
        response = await self.client.post(url, json=body, headers=auth(key))
        assert response.status_code in (200, 201, 202), response.text
        return response.json()

    async def environment_id(self) -> str:
        env = "scan-alpha"
        response = await self.client.put(
            f"/v1/environments/{env}", json=house.environment(), headers=auth(KEYS["admin"])
        )
        assert response.status_code in (200, 201), response.text
        return env

    async def session_id(self) -> str:
        body = {"instruction": house.INSTRUCTION, "environment_id": await self.environment_id()}
        sid = str((await self._post("/v1/sessions", body, KEYS["robot"]))["id"])
        self.ids.add(sid)
        return sid

    async def job_id(self) -> str:
        sid = await self.session_id()
        out = await self._post(
            f"/v1/sessions/{sid}/finish", {"reference_path": house.REFERENCE}, KEYS["robot"]
        )
        job = str(out["reflection_job"]["id"])
        self.ids.add(job)
        # done before it is used, so nothing changes it behind the read-back of a refused write
        await wait_job(self.client, job, headers=auth(KEYS["admin"]))
        return job

    async def task_id(self) -> str:
        task = f"task-alpha-{next(_ids)}"
        body = {
            "instruction": house.INSTRUCTION,
            "environment_id": await self.environment_id(),
            "goal": "kitchen",
        }
        response = await self.client.put(f"/v1/tasks/{task}", json=body, headers=auth(KEYS["admin"]))
        assert response.status_code == 201, response.text
        self.ids.add(task)
        return task

    async def experience_id(self) -> str:
        body = {"id": f"exp-alpha-{next(_ids)}", "landmarks": ["stove"], "instruction": "Stop at the stove."}
        exp = str((await self._post("/v1/experiences", body, KEYS["admin"]))["id"])
        self.ids.add(exp)
        return exp

    async def fleet_id(self) -> str:
        return "alpha"

    async def key_id(self) -> str:
        key = await self._post("/v1/fleets/alpha/keys", {"role": "robot", "label": "matrix"}, KEYS["admin"])
        self.ids.add(str(key["id"]))
        return str(key["id"])


def example(operation_id: str) -> tuple[Any, str | None]:
    """A valid request body for each operation with one (JSON, or the raw JSON Lines of an import)."""
    n = next(_ids)
    bodies: dict[str, Any] = {
        "put_environment": house.environment(),
        "put_task": {"instruction": house.INSTRUCTION, "environment_id": "scan-alpha", "goal": "kitchen"},
        "create_session": {"instruction": house.INSTRUCTION},
        "post_step": {"step_index": 0, "observation": house.observation("hall0")},
        "post_walk_on": {"place": 1, "observation": house.observation("hall1")},
        "finish_session": {"reference_path": house.REFERENCE},
        "create_experience": {
            "id": f"exp-new-{n}",
            "landmarks": ["sofa"],
            "instruction": "Walk to the sofa.",
        },
        "patch_experience": {"instruction": "Walk to the stove and stop."},
        "search_experiences": {"query": "stop at the stove", "k": 5},
        "create_fleet": {"id": f"gamma-{n}", "name": "Gamma"},
        "patch_fleet": {"name": "Alpha"},
        "create_key": {"role": "viewer", "label": "matrix"},
    }
    if operation_id == "import_experiences":
        line = {
            "id": f"exp-import-{n}",
            "version": 1,
            "landmarks": ["stove"],
            "instruction": "Find the stove.",
        }
        return json.dumps(line) + "\n", "application/x-ndjson"
    return bodies.get(operation_id), None


def operations() -> list[tuple[str, str, str, list[str]]]:
    out = []
    for path, ops in OPENAPI["paths"].items():
        for method, op in ops.items():
            out.append(
                (method.upper(), path, op["operationId"].split("_v1_")[0], list(op.get("x-roles", [])))
            )
    return out


RESOURCES = ("environment_id", "session_id", "job_id", "experience_id", "fleet_id", "key_id", "task_id")
# Where alpha's admin reads back what a write names (the resource itself, or the list a create adds to).
READ_BACK = {
    "environment_id": "/v1/environments/{environment_id}",
    "session_id": "/v1/sessions/{session_id}",
    "job_id": "/v1/jobs/{job_id}",
    "experience_id": "/v1/experiences/{experience_id}",
    "fleet_id": "/v1/fleets/alpha",
    "key_id": "/v1/fleets/alpha/keys",
    "task_id": "/v1/tasks/{task_id}",
}
LISTS = {
    "/v1/sessions": "/v1/sessions?limit=500",
    "/v1/experiences": "/v1/experiences?limit=500",
    "/v1/experiences/import": "/v1/experiences?limit=500",
    "/v1/fleets": "/v1/fleets",
    "/v1/fleets/{fleet_id}/keys": "/v1/fleets/alpha/keys",
}


async def resolve(fleet: AlphaFleet, path: str) -> tuple[str, str | None]:
    """The URL to call (fresh resources of alpha's filled in) and where its owner reads back what it names."""
    url, back = path, None
    for name in RESOURCES:
        if "{" + name + "}" in url:
            maker: Callable[[], Awaitable[str]] = getattr(fleet, name)
            value = await maker()
            url = url.replace("{" + name + "}", value)
            back = READ_BACK[name].replace("{" + name + "}", value)
    if back is None:
        back = LISTS.get(path)
    return url, back


async def send(client: httpx.AsyncClient, method: str, url: str, op: str, key: str | None) -> httpx.Response:
    body, content_type = example(op)
    headers = auth(key)
    if content_type is not None:
        headers["Content-Type"] = content_type
        return await client.request(method, url, content=body, headers=headers)
    return await client.request(method, url, json=body, headers=headers)


async def call(
    client: httpx.AsyncClient,
    fleet: AlphaFleet,
    method: str,
    path: str,
    op: str,
    key: str | None,
    *,
    foreign: bool = False,
) -> httpx.Response:
    """One request; a refused write is checked to have changed nothing its owner can read back, and so is
    any write of another fleet (`foreign`: an upsert of beta's lands in beta, never on alpha's resource)."""
    url, back = await resolve(fleet, path)
    write = method in ("POST", "PUT", "PATCH", "DELETE") and op not in READ_ONLY_POSTS
    before = await read_back(client, back) if write and back else None
    response = await send(client, method, url, op, key)
    if before is not None and (foreign or response.status_code in (401, 403, 404)):
        after = await read_back(client, back)
        assert after == before, f"{method} {path} was refused ({response.status_code}) but changed {back}"
    return response


# POSTs that read (search) or that an operator's own fleet changes make no write to alpha's resources.
READ_ONLY_POSTS = {"search_experiences"}


async def read_back(client: httpx.AsyncClient, url: str) -> tuple[int, str]:
    response = await client.get(url, headers=auth(KEYS["admin"]))
    return response.status_code, response.text


def test_every_operation_says_who_may_call_it() -> None:
    for method, path, op, roles in operations():
        if path in PUBLIC:
            assert roles == [], (method, path)
            continue
        assert roles, f"{method} {path} names no role (x-roles) in the contract"
        assert set(roles) <= {"robot", "viewer", "admin", "operator"}
        if op != "who_am_i" and not path.startswith("/v1/fleets"):
            assert "operator" not in roles, f"an operator manages fleets and keys only ({method} {path})"
        assert example(op)[0] is not None or method in ("GET", "DELETE") or op in BODYLESS, op


async def test_role_by_fleet_matrix(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=BOOTSTRAP)) as client:
        alpha = AlphaFleet(client)
        for make in (alpha.job_id, alpha.experience_id, alpha.key_id):  # so every list has some of alpha's
            await make()
        failures: list[str] = []
        for method, path, op, roles in operations():
            if path in PUBLIC:
                continue
            fleet_path = path.startswith("/v1/fleets/")
            # Without a key.
            response = await call(client, alpha, method, path, op, None)
            if response.status_code != 401:
                failures.append(f"{method} {path} without a key: {response.status_code}")
            # Every role of the resource's own fleet, and the operator.
            for role, key in KEYS.items():
                response = await call(client, alpha, method, path, op, key)
                code = response.status_code
                if role in roles:
                    if code in (401, 403, 404) or code >= 500:
                        failures.append(f"{method} {path} as alpha's {role}: {code} {response.text[:160]}")
                elif code != 403:
                    failures.append(f"{method} {path} as alpha's {role} (not admitted): {code}")
            # Every admitted role of another fleet: alpha's resources do not exist for it, and lists hold none.
            for role, key in OTHER.items():
                if role not in roles:
                    continue
                response = await call(client, alpha, method, path, op, key, foreign=True)
                code = response.status_code
                if code >= 500:
                    failures.append(f"{method} {path} as beta's {role}: {code}")
                elif fleet_path:
                    if code != 403:
                        failures.append(f"{method} {path} on alpha as beta's {role}: {code}, not 403")
                elif "{" in path and op not in ("put_environment", "put_task"):  # upserts into its own fleet
                    if code != 404:
                        failures.append(
                            f"{method} {path} on alpha's resource as beta's {role}: {code}, not 404"
                        )
                else:
                    # the id beta itself named in the path comes back in its own upsert's answer: not a leak
                    named = response.request.url.path
                    leaked = [i for i in alpha.ids if i in response.text and i not in named]
                    # beta's task rests only on beta's own graph of that id: none (404), a robot's (409), or
                    # one its admin vouched for (its own task, 201)
                    refused_task = op == "put_task" and code in (404, 409)
                    if (code >= 400 and not refused_task) or leaked:
                        failures.append(f"{method} {path} as beta's {role}: {code}, alpha's {leaked} visible")
        assert not failures, "\n".join(failures)


@pytest.mark.parametrize("role", ["robot", "viewer", "admin"])
async def test_another_fleets_environment_is_its_own(app_factory: AppFactory, role: str) -> None:
    """The same environment id in two fleets is two graphs: beta registering `scan-alpha` leaves alpha's as
    it was, and neither sees the other's."""
    async with running(app_factory(api_keys=BOOTSTRAP)) as client:
        env = await AlphaFleet(client).environment_id()
        small = {
            "nodes": [{"id": "a", "position": [0, 0, 0]}, {"id": "b", "position": [1, 0, 0]}],
            "edges": [["a", "b"]],
        }
        if role != "viewer":
            made = await client.put(f"/v1/environments/{env}", json=small, headers=auth(OTHER[role]))
            assert made.status_code == 201
            assert (await client.get(f"/v1/environments/{env}", headers=auth(OTHER[role]))).json()[
                "node_count"
            ] == 2
        mine = await client.get(f"/v1/environments/{env}", headers=auth(KEYS["viewer"]))
        assert mine.json()["node_count"] == len(house.environment()["nodes"])
