"""Fleets and keys: bootstrap `key:role@fleet`, keys created, rotated and revoked through the API (hashed, in
effect without a restart), and fleets that never see each other's sessions, jobs, events or overview."""

from __future__ import annotations

import hashlib

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from app.db.models import ApiKeyRow, EventRow, JobRow, SessionRow
from app.services.fleets.service import KEY_PREFIX
from app.settings import Settings
from tests import house
from tests.service import AppFactory, bootstrap_keys, error_of, resources_of, running, strong_key

# every key is the strong_key of its name (op, ra, ...): SEVLN_API_KEYS refuses short ones
BOOTSTRAP = bootstrap_keys(
    "op:operator,ra:robot@alpha,va:viewer@alpha,aa:admin@alpha,rb:robot@beta,vb:viewer@beta,ab:admin@beta"
)


def auth(key: str) -> dict[str, str]:
    """The header of the bootstrap key named `key` (op, ra, ...), or of a key the API created (`sevln_...`)."""
    return {"Authorization": f"Bearer {key if key.startswith(KEY_PREFIX) else strong_key(key)}"}


def test_a_created_key_carries_at_least_128_random_bits() -> None:
    """Keys must be strong: a valid key keeps working while its address is locked out for guessing."""
    import string

    from app.services.fleets.service import new_key_secret

    alphabet = set(string.ascii_letters + string.digits + "-_")  # base64url: 6 bits a character
    secrets = {new_key_secret() for _ in range(200)}
    assert len(secrets) == 200
    for secret in secrets:
        assert secret.startswith(KEY_PREFIX)
        random_part = secret.removeprefix(KEY_PREFIX)
        assert set(random_part) <= alphabet
        assert (
            len(random_part) * 6 >= 128 + 6
        )  # at least 128 bits, with room for the last character's padding
    # the alphabet is really used (not, say, hex only): across 200 keys every kind of character shows up
    seen = set().union(*(set(s.removeprefix(KEY_PREFIX)) for s in secrets))
    assert seen & set(string.ascii_lowercase) and seen & set(string.ascii_uppercase) and seen & set("-_")


def test_bootstrap_keys_name_their_fleet() -> None:
    a, b, c = strong_key("a"), strong_key("b"), strong_key("c")
    settings = Settings(_env_file=None, api_keys=f"{a}:robot,{b}:viewer@north-1,{c}:operator")  # type: ignore[call-arg]
    assert settings.keys == {
        a: ("robot", "default"),
        b: ("viewer", "north-1"),
        c: ("operator", "default"),
    }
    for bad in (f"{a}:robot@North", f"{a}:robot@-x", f"{a}:pilot@x", f"{a}:robot@" + "x" * 25):
        with pytest.raises(ValueError, match="key:role@fleet"):
            Settings(_env_file=None, api_keys=bad)  # type: ignore[call-arg]


async def test_keys_are_created_rotated_and_revoked_without_a_restart(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=BOOTSTRAP, key_cache_s=60.0)) as client:
        made = await client.post("/v1/fleets", json={"id": "gamma", "name": "Gamma"}, headers=auth("op"))
        assert made.status_code == 201 and made.json()["id"] == "gamma"
        again = await client.post("/v1/fleets", json={"id": "gamma"}, headers=auth("op"))
        assert again.status_code == 409 and error_of(again) == "Conflict"
        assert (await client.post("/v1/fleets", json={"id": "delta"}, headers=auth("aa"))).status_code == 403
        bad = await client.post("/v1/fleets", json={"id": "Not A Fleet"}, headers=auth("op"))
        assert bad.status_code == 422

        admin = (
            await client.post(
                "/v1/fleets/gamma/keys", json={"role": "admin", "label": "ops"}, headers=auth("op")
            )
        ).json()
        robot = (
            await client.post("/v1/fleets/gamma/keys", json={"role": "robot"}, headers=auth(admin["key"]))
        ).json()
        me = (await client.get("/v1/me", headers=auth(robot["key"]))).json()
        assert me == {
            "role": "robot",
            "fleet_id": "gamma",
            "fingerprint": robot["fingerprint"],
            "operator": False,
        }

        # SQL holds the hash only; listings never show a secret.
        async with resources_of(client).db() as db:
            rows = (await db.execute(select(ApiKeyRow).where(ApiKeyRow.fleet_id == "gamma"))).scalars().all()
        assert {r.key_hash for r in rows} == {
            hashlib.sha256(k["key"].encode()).hexdigest() for k in (admin, robot)
        }
        listed = await client.get("/v1/fleets/gamma/keys", headers=auth(admin["key"]))
        assert robot["key"] not in listed.text and admin["key"] not in listed.text
        assert {k["role"] for k in listed.json()} == {"admin", "robot"}

        # A fleet's admin manages its own fleet only, and never operator keys.
        assert (await client.get("/v1/fleets/alpha/keys", headers=auth(admin["key"]))).status_code == 403
        assert (
            await client.post("/v1/fleets/gamma/keys", json={"role": "operator"}, headers=auth(admin["key"]))
        ).status_code == 403
        assert [f["id"] for f in (await client.get("/v1/fleets", headers=auth(admin["key"]))).json()] == [
            "gamma"
        ]
        every = {f["id"] for f in (await client.get("/v1/fleets", headers=auth("op"))).json()}
        assert {"default", "alpha", "beta", "gamma"} <= every
        # The operator manages fleets and keys, and reads no fleet's sessions.
        assert (await client.get("/v1/sessions", headers=auth("op"))).status_code == 403

        # Rotation: the old secret stops at once (in this process), the new one works, same id and role.
        rotated = await client.post(f"/v1/fleets/gamma/keys/{robot['id']}/rotate", headers=auth(admin["key"]))
        assert rotated.status_code == 200
        new = rotated.json()
        assert new["id"] == robot["id"] and new["key"] != robot["key"] and new["rotated_at"]
        assert (await client.get("/v1/sessions", headers=auth(robot["key"]))).status_code == 401
        assert (await client.get("/v1/sessions", headers=auth(new["key"]))).status_code == 200

        revoked = await client.delete(f"/v1/fleets/gamma/keys/{robot['id']}", headers=auth(admin["key"]))
        assert revoked.status_code == 200 and revoked.json()["revoked_at"]
        assert (await client.get("/v1/sessions", headers=auth(new["key"]))).status_code == 401
        gone = await client.delete(f"/v1/fleets/gamma/keys/{robot['id']}", headers=auth(admin["key"]))
        assert gone.status_code == 404
        assert (
            await client.post("/v1/fleets/nowhere/keys", json={"role": "robot"}, headers=auth("op"))
        ).status_code == 404


async def test_a_key_revoked_by_another_process_stops_within_the_cache_time(app_factory: AppFactory) -> None:
    """Two API processes on one database: a revocation through one reaches the other within key_cache_s."""
    first, second = (
        app_factory(api_keys=BOOTSTRAP, key_cache_s=0.2),
        app_factory(api_keys=BOOTSTRAP, key_cache_s=0.2),
    )
    async with running(first) as one, running(second) as two:
        key = (await one.post("/v1/fleets/alpha/keys", json={"role": "viewer"}, headers=auth("aa"))).json()
        assert (await two.get("/v1/sessions", headers=auth(key["key"]))).status_code == 200
        assert (await one.delete(f"/v1/fleets/alpha/keys/{key['id']}", headers=auth("aa"))).status_code == 200
        import asyncio

        await asyncio.sleep(0.3)
        assert (await two.get("/v1/sessions", headers=auth(key["key"]))).status_code == 401


async def test_fleets_never_see_each_others_sessions_jobs_or_overview(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=BOOTSTRAP)) as client:
        for key in ("aa", "ab"):
            assert (
                await client.put("/v1/environments/scan1", json=house.environment(), headers=auth(key))
            ).status_code == 201
        body = {"instruction": house.INSTRUCTION, "environment_id": "scan1"}
        sa = (await client.post("/v1/sessions", json=body, headers=auth("ra"))).json()["id"]
        sb = (await client.post("/v1/sessions", json=body, headers=auth("rb"))).json()["id"]
        step = {"step_index": 0, "observation": house.observation("hall0")}
        assert (
            await client.post(f"/v1/sessions/{sa}/steps", json=step, headers=auth("rb"))
        ).status_code == 404
        assert (
            await client.post(f"/v1/sessions/{sa}/steps", json=step, headers=auth("ab"))
        ).status_code == 404
        assert (
            await client.post(f"/v1/sessions/{sa}/steps", json=step, headers=auth("aa"))
        ).status_code == 200
        finished = await client.post(
            f"/v1/sessions/{sa}/finish", json={"reference_path": house.REFERENCE}, headers=auth("ra")
        )
        job = finished.json()["reflection_job"]["id"]
        assert (await client.get(f"/v1/jobs/{job}", headers=auth("vb"))).status_code == 404
        assert (await client.get(f"/v1/jobs/{job}", headers=auth("va"))).status_code == 200
        listed = (await client.get("/v1/sessions", headers=auth("vb"))).json()["items"]
        assert [s["id"] for s in listed] == [sb]
        summaries = (await client.get("/v1/overview/sessions", headers=auth("vb"))).json()["items"]
        assert [s["id"] for s in summaries] == [sb]
        overview = (await client.get("/v1/overview", headers=auth("vb"))).json()
        assert overview["caller"]["fleet_id"] == "beta" and overview["sessions"]["finished"] == 0
        assert (await client.get(f"/v1/overview/sessions/{sa}", headers=auth("vb"))).status_code == 404

        async with resources_of(client).db() as db:
            fleets = dict((await db.execute(select(SessionRow.id, SessionRow.fleet_id))).all())
            job_fleet = (await db.execute(select(JobRow.fleet_id).where(JobRow.id == job))).scalar_one()
            event_fleets = set(
                (await db.execute(select(EventRow.fleet_id).where(EventRow.session_id == sa))).scalars()
            )
        assert fleets == {sa: "alpha", sb: "beta"} and job_fleet == "alpha" and event_fleets == {"alpha"}


def test_event_streams_carry_only_the_callers_fleet(app_factory: AppFactory) -> None:
    with TestClient(app_factory(api_keys=BOOTSTRAP)) as tc:
        body = {"instruction": house.INSTRUCTION}
        sa = tc.post("/v1/sessions", json=body, headers=auth("ra")).json()["id"]
        sb = tc.post("/v1/sessions", json=body, headers=auth("rb")).json()["id"]
        with (
            pytest.raises(WebSocketDisconnect) as info,
            tc.websocket_connect(f"/v1/sessions/{sa}/events?token={strong_key('vb')}") as ws,
        ):
            ws.receive_json()
        assert info.value.code == 4404
        with tc.websocket_connect(f"/v1/events?after_id=0&token={strong_key('vb')}") as ws:
            first = ws.receive_json()
            assert first["session_id"] == sb and first["fleet_id"] == "beta"
            tc.post(f"/v1/sessions/{sa}/finish", json={}, headers=auth("ra"))
            tc.post(f"/v1/sessions/{sb}/finish", json={}, headers=auth("rb"))
            seen = [ws.receive_json() for _ in range(2)]
        assert {m["session_id"] for m in seen} == {sb}
        assert [m["type"] for m in seen] == ["session.stopped", "session.finished"]


async def test_experience_stays_in_its_fleet_until_an_admin_shares_it(app_factory: AppFactory) -> None:
    """Each fleet retrieves only what its own sessions taught it, under its own admission policy; sharing is
    an export by one fleet's admin imported by the other's."""
    async with running(app_factory(api_keys=BOOTSTRAP)) as client:
        opened = await client.patch("/v1/fleets/alpha", json={"admission": "open"}, headers=auth("aa"))
        assert opened.status_code == 200 and opened.json()["admission"] == "open"
        assert (
            await client.patch("/v1/fleets/alpha", json={"admission": "open"}, headers=auth("ab"))
        ).status_code == 403
        for key in ("aa", "ab"):
            await client.put("/v1/environments/scan1", json=house.environment(), headers=auth(key))

        async def episode(robot: str, feedback: dict | None = None) -> tuple[str, dict]:
            body = {"instruction": house.INSTRUCTION, "environment_id": "scan1"}
            made = (await client.post("/v1/sessions", json=body, headers=auth(robot))).json()
            for i, vp in enumerate(house.REFERENCE):
                step = {"step_index": i, "observation": house.observation(vp)}
                out = (
                    await client.post(f"/v1/sessions/{made['id']}/steps", json=step, headers=auth(robot))
                ).json()
                if out["done"]:
                    break
            finish = {"reference_path": house.REFERENCE, **({"feedback": feedback} if feedback else {})}
            done = (
                await client.post(f"/v1/sessions/{made['id']}/finish", json=finish, headers=auth(robot))
            ).json()
            job = (
                await client.get(f"/v1/jobs/{done['reflection_job']['id']}?wait_s=20", headers=auth(robot))
            ).json()
            assert job["status"] == "done", job
            return made["id"], job

        comment = {"success": True, "comment": "fine"}
        _, ja = await episode("ra", comment)
        _, jb = await episode("rb", comment)
        (ea,), (eb,) = ja["result"]["experience_ids"], jb["result"]["experience_ids"]
        a = (await client.get(f"/v1/experiences/{ea}", headers=auth("va"))).json()
        b = (await client.get(f"/v1/experiences/{eb}", headers=auth("vb"))).json()
        # alpha admits commented experience at once; beta (the server's `verified`) quarantines it
        assert a["status"] == "active" and b["status"] == "quarantined"
        assert a["metadata"]["provenance"]["fleet"] == "alpha" and a["metadata"]["provenance"][
            "key"
        ].startswith("robot:")
        assert (await client.get(f"/v1/experiences/{ea}", headers=auth("vb"))).status_code == 404

        body = {"instruction": house.INSTRUCTION, "environment_id": "scan1"}
        in_alpha = (await client.post("/v1/sessions", json=body, headers=auth("ra"))).json()
        in_beta = (await client.post("/v1/sessions", json=body, headers=auth("rb"))).json()
        assert ea in [e["id"] for e in in_alpha["experiences"]]
        assert in_beta["experiences"] == []  # its own is quarantined, and alpha's is not its to see
        hits = (
            await client.post("/v1/experiences/search", json={"query": house.INSTRUCTION}, headers=auth("vb"))
        ).json()
        assert hits == []

        exported = await client.get("/v1/experiences/export", headers=auth("aa"))
        lines = [line for line in exported.text.splitlines() if line]
        assert [json_id(line) for line in lines] == [ea]
        imported = await client.post(
            "/v1/experiences/import",
            content=exported.content,
            headers={**auth("ab"), "Content-Type": "application/x-ndjson"},
        )
        assert imported.json()["created"] == 1
        # beta's `verified` admission quarantines what it imports, whatever the file says, until its admin approves
        copy = (await client.get(f"/v1/experiences/{ea}", headers=auth("vb"))).json()
        assert copy["status"] == "quarantined" and copy["metadata"]["provenance"]["imported"] is True
        held = (await client.post("/v1/sessions", json=body, headers=auth("rb"))).json()
        assert ea not in [e["id"] for e in held["experiences"]]
        approved = await client.patch(f"/v1/experiences/{ea}", json={"status": "active"}, headers=auth("ab"))
        assert approved.status_code == 200, approved.text
        again = (await client.post("/v1/sessions", json=body, headers=auth("rb"))).json()
        assert ea in [e["id"] for e in again["experiences"]]
        # the copy is beta's: alpha's row is untouched, and each fleet's history is its own
        history_b = (await client.get(f"/v1/experiences/{ea}/history", headers=auth("vb"))).json()
        assert sorted(h["action"] for h in history_b) == ["imported", "status"]
        assert [
            h["action"]
            for h in (await client.get(f"/v1/experiences/{ea}/history", headers=auth("va"))).json()
        ] == ["created"]


def json_id(line: str) -> str:
    import json

    return str(json.loads(line)["id"])


async def test_processes_starting_together_create_the_bootstrap_fleets_once(app_factory: AppFactory) -> None:
    """Several API processes start at once on one database: each makes sure the bootstrap fleets exist, and a
    race on the same fleet is no start-up failure (on PostgreSQL the four transactions below really race)."""
    import asyncio

    from sqlalchemy import delete

    from app.db.models import FleetRow

    async with running(app_factory(api_keys=BOOTSTRAP)) as client:
        resources = resources_of(client)
        async with resources.db.begin() as db:
            await db.execute(delete(FleetRow).where(FleetRow.id.in_(["alpha", "beta"])))
        await asyncio.gather(*(resources.fleets.ensure_bootstrap_fleets() for _ in range(4)))
        async with resources.db() as db:
            ids = sorted((await db.execute(select(FleetRow.id))).scalars())
        assert ids == ["alpha", "beta", "default"]
