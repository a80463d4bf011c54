"""Bounded storage: a session's metadata is capped, step images are kept only when asked (their size and hash
always), step observations expire after the retention, and per-fleet quotas refuse what would pass them with a
409 `QuotaExceeded` (an operator may set a fleet's own; its admin may not)."""

from __future__ import annotations

import base64
import hashlib
from typing import Any

import httpx
from sqlalchemy import select

from app.db.models import SessionRow, StepRow
from app.services.sessions.retention import sweep_observations
from tests import house
from tests.service import AppFactory, bootstrap_keys, error_of, resources_of, running, strong_key

KEYS = bootstrap_keys("op:operator,ra:robot@alpha,aa:admin@alpha,rb:robot@beta")
IMAGE = "data:image/png;base64," + base64.b64encode(b"\x89PNG" + bytes(range(256)) * 40).decode()


def auth(name: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {strong_key(name)}"}


def _with_image(vp: str) -> dict[str, Any]:
    obs = house.observation(vp)
    obs["views"][0]["image"] = IMAGE
    return obs


async def _steps(client: httpx.AsyncClient, sid: str) -> list[StepRow]:
    async with resources_of(client).db() as db:
        stmt = select(StepRow).where(StepRow.session_id == sid).order_by(StepRow.id)
        return list((await db.execute(stmt)).scalars().all())


async def test_metadata_over_16_kb_is_a_422(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        over = await client.post(
            "/v1/sessions", json={"instruction": house.INSTRUCTION, "metadata": {"blob": "x" * 16_400}}
        )
        assert over.status_code == 422 and error_of(over) == "ValidationError"
        assert "metadata is 16411 bytes as JSON; the limit is 16384" in over.json()["detail"]
        at = await client.post(
            "/v1/sessions", json={"instruction": house.INSTRUCTION, "metadata": {"blob": "x" * 16_360}}
        )
        assert at.status_code == 201 and len(at.json()["metadata"]["blob"]) == 16_360


async def test_step_images_are_stored_as_their_size_and_hash_unless_kept(app_factory: AppFactory) -> None:
    digest = hashlib.sha256(IMAGE.encode()).hexdigest()
    for keep in (False, True):
        async with running(app_factory(keep_step_images=keep)) as client:
            sid = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()["id"]
            step = await client.post(
                f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": _with_image("hall0")}
            )
            assert step.status_code == 200, step.text
            (row,) = await _steps(client, sid)
            view = row.observation["views"][0]
            if keep:
                assert view["image"] == IMAGE and "image_stored" not in view
            else:
                assert view["image"] is None
                assert view["image_stored"] == {"chars": len(IMAGE), "sha256": digest}
                assert view["text"] == house.observation("hall0")["views"][0]["text"]  # the text stays
            async with resources_of(client).db() as db:
                stored = (await db.get(SessionRow, sid)).stored_bytes  # type: ignore[union-attr]
            assert (stored > len(IMAGE)) is keep  # what the session counts against SEVLN_QUOTA_BYTES


async def test_observations_past_the_retention_are_expired_and_the_decisions_stay(
    app_factory: AppFactory,
) -> None:
    async with running(app_factory(step_observation_retention_days=1.0)) as client:
        sid = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()["id"]
        for i, vp in enumerate(house.REFERENCE[:2]):
            resp = await client.post(
                f"/v1/sessions/{sid}/steps", json={"step_index": i, "observation": house.observation(vp)}
            )
            assert resp.status_code == 200
        resources = resources_of(client)
        assert await sweep_observations(resources.db, resources.settings) == 0  # both are younger than a day
        resources.settings.step_observation_retention_days = 1e-9  # ~0.1 ms: both are older now
        assert await sweep_observations(resources.db, resources.settings) == 2
        assert await sweep_observations(resources.db, resources.settings) == 0  # nothing twice
        rows = await _steps(client, sid)
        assert [r.observation for r in rows] == [{"expired": True}, {"expired": True}]
        assert all(r.observation_expired and r.response["action"] for r in rows)
        # what reads the steps still answers: the session, its map, a replayed step
        assert (await client.get(f"/v1/sessions/{sid}")).json()["step_count"] == 2
        assert (await client.get(f"/v1/sessions/{sid}/map")).status_code == 200
        replay = await client.post(
            f"/v1/sessions/{sid}/steps", json={"step_index": 1, "observation": house.observation("hall1")}
        )
        assert replay.status_code == 200 and replay.json() == rows[1].response


async def test_fleet_quotas_refuse_sessions_environments_and_bytes_with_a_sentence(
    app_factory: AppFactory,
) -> None:
    app = app_factory(api_keys=KEYS, quota_sessions=2, quota_environments=1)
    async with running(app) as client:
        body = {"instruction": house.INSTRUCTION}
        for _ in range(2):
            assert (await client.post("/v1/sessions", json=body, headers=auth("ra"))).status_code == 201
        full = await client.post("/v1/sessions", json=body, headers=auth("ra"))
        assert full.status_code == 409 and error_of(full) == "QuotaExceeded"
        assert "Fleet 'alpha' holds 2 sessions, its quota of 2" in full.json()["detail"]
        # another fleet has its own count
        assert (await client.post("/v1/sessions", json=body, headers=auth("rb"))).status_code == 201

        env = house.environment()
        assert (await client.put("/v1/environments/a", json=env, headers=auth("aa"))).status_code == 201
        again = await client.put("/v1/environments/a", json=env, headers=auth("aa"))
        assert again.status_code == 200  # the same id again is no new environment
        second = await client.put("/v1/environments/b", json=env, headers=auth("aa"))
        assert second.status_code == 409 and "holds 1 environments, its quota of 1" in second.json()["detail"]

        # the fleet's admin may not raise its own quotas; an operator may, and may set a byte quota
        own = await client.patch("/v1/fleets/alpha", json={"quotas": {"sessions": 10}}, headers=auth("aa"))
        assert own.status_code == 403 and "Only an operator" in own.json()["detail"]
        raised = await client.patch(
            "/v1/fleets/alpha", json={"quotas": {"sessions": 10, "bytes": 1}}, headers=auth("op")
        )
        assert raised.status_code == 200 and raised.json()["quotas"] == {
            "sessions": 10,
            "environments": None,
            "experiences": None,
            "bytes": 1,
        }
        over_bytes = await client.post("/v1/sessions", json=body, headers=auth("ra"))
        assert over_bytes.status_code == 409 and "bytes of stored sessions" in over_bytes.json()["detail"]
        cleared = await client.patch("/v1/fleets/alpha", json={"quotas": None}, headers=auth("op"))
        assert cleared.status_code == 200 and cleared.json()["quotas"] is None
        bad = await client.patch("/v1/fleets/alpha", json={"quotas": {"robots": 3}}, headers=auth("op"))
        assert bad.status_code == 422 and error_of(bad) == "ValidationError"
