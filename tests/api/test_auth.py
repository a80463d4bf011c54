"""Roles: robot, viewer, admin via Bearer keys (and ?token= on WebSockets); open mode only on loopback."""

from __future__ import annotations

import pytest
import typer
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.cli import check_bind
from app.settings import Settings
from tests import house
from tests.service import AppFactory, bootstrap_keys, error_of, running, strong_key

# every key is the strong_key of its name (robot-key, ...): SEVLN_API_KEYS refuses short ones
KEYS = bootstrap_keys("robot-key:robot,viewer-key:viewer,admin-key:admin")


def _auth(key: str) -> dict[str, str]:
    """The header of the key named `key` (a name not in KEYS is an unknown key)."""
    return {"Authorization": f"Bearer {strong_key(key)}"}


async def test_keys_and_roles(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=KEYS)) as client:
        missing = await client.post("/v1/sessions", json={"instruction": "go to the kitchen"})
        assert missing.status_code == 401 and error_of(missing) == "Unauthorized"
        assert missing.headers["www-authenticate"] == "Bearer"
        wrong = await client.get("/v1/sessions", headers=_auth("nope"))
        assert wrong.status_code == 401

        viewer_post = await client.post(
            "/v1/sessions", json={"instruction": "go"}, headers=_auth("viewer-key")
        )
        assert viewer_post.status_code == 403 and error_of(viewer_post) == "Forbidden"
        made = await client.post(
            "/v1/sessions", json={"instruction": "go to the kitchen"}, headers=_auth("robot-key")
        )
        assert made.status_code == 201
        sid = made.json()["id"]
        for key in ("robot-key", "viewer-key", "admin-key"):
            assert (await client.get(f"/v1/sessions/{sid}", headers=_auth(key))).status_code == 200
        step = {"step_index": 0, "observation": house.observation("hall0")}
        assert (
            await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("viewer-key"))
        ).status_code == 403
        assert (
            await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-key"))
        ).status_code == 200

        assert (await client.get("/v1/experiences", headers=_auth("robot-key"))).status_code == 403
        assert (await client.get("/v1/experiences", headers=_auth("viewer-key"))).status_code == 200
        body = {"landmarks": ["sofa"], "instruction": "walk to the sofa"}
        assert (
            await client.post("/v1/experiences", json=body, headers=_auth("viewer-key"))
        ).status_code == 403
        created = await client.post("/v1/experiences", json=body, headers=_auth("admin-key"))
        assert created.status_code == 201
        history = (
            await client.get(f"/v1/experiences/{created.json()['id']}/history", headers=_auth("viewer-key"))
        ).json()
        assert history[0]["actor"].startswith("admin:") and strong_key("admin-key") not in history[0]["actor"]
        assert (await client.get("/v1/experiences/export", headers=_auth("viewer-key"))).status_code == 403
        assert (await client.get("/healthz")).status_code == 200


def test_websocket_token(app_factory: AppFactory) -> None:
    with TestClient(app_factory(api_keys=KEYS)) as tc:
        for url, code in [
            ("/v1/events", 4401),
            ("/v1/events?token=bad", 4401),
            (f"/v1/events?token={strong_key('robot-key')}", 4403),
        ]:
            with pytest.raises(WebSocketDisconnect) as info, tc.websocket_connect(url) as ws:
                ws.receive_json()
            assert info.value.code == code
        sid = tc.post(
            "/v1/sessions", json={"instruction": "go to the kitchen"}, headers=_auth("robot-key")
        ).json()["id"]
        with tc.websocket_connect(f"/v1/sessions/{sid}/events?token={strong_key('viewer-key')}") as ws:
            assert ws.receive_json()["type"] == "session.created"
        with tc.websocket_connect(f"/v1/sessions/{sid}/events", headers=_auth("admin-key")) as ws:
            assert ws.receive_json()["type"] == "session.created"


def test_open_mode_only_binds_loopback() -> None:
    open_settings = Settings(_env_file=None)  # type: ignore[call-arg]
    check_bind(open_settings, "127.0.0.1")
    check_bind(open_settings, "::1")
    with pytest.raises(typer.BadParameter, match="no API keys"):
        check_bind(open_settings, "0.0.0.0")
    check_bind(Settings(_env_file=None, api_keys=KEYS), "0.0.0.0")  # type: ignore[call-arg]


def test_malformed_keys_are_refused() -> None:
    with pytest.raises(ValueError, match="key:role"):
        Settings(_env_file=None, api_keys="k:superuser")  # type: ignore[call-arg]


def test_a_bootstrap_key_shorter_than_32_characters_is_refused_without_being_echoed() -> None:
    """A key that a robot could guess past the per-address limit (or that a valid key's address lock-out would
    let through) is refused at settings load, with a sentence that names the setting and the rule."""
    short = "only-31-characters-long-secret!"
    assert len(short) == 31
    with pytest.raises(ValueError) as info:
        Settings(_env_file=None, api_keys=f"{'a' * 32}:admin,{short}:robot@north")  # type: ignore[call-arg]
    text = str(info.value)
    assert "SEVLN_API_KEYS" in text and "at least 32 characters" in text
    assert "2nd entry" in text and "robot@north" in text
    assert short not in text and "a" * 32 not in text
    long_enough = Settings(_env_file=None, api_keys=f"{'b' * 32}:robot")  # type: ignore[call-arg]
    assert long_enough.keys == {"b" * 32: ("robot", "default")}


def test_serve_refuses_a_short_key_with_the_sentence_and_no_traceback() -> None:
    from typer.testing import CliRunner

    from app.cli import cli

    result = CliRunner().invoke(cli, ["serve"], env={"SEVLN_API_KEYS": "tiny-key:admin"})
    assert result.exit_code == 2
    assert "at least 32 characters" in result.output and "tiny-key" not in result.output
    assert "Traceback" not in result.output


async def test_only_the_starting_key_or_an_admin_steps_and_finishes_a_session(
    app_factory: AppFactory,
) -> None:
    keys = bootstrap_keys("robot-a:robot,robot-b:robot,admin-key:admin")
    async with running(app_factory(api_keys=keys)) as client:
        made = await client.post(
            "/v1/sessions", json={"instruction": "go to the kitchen"}, headers=_auth("robot-a")
        )
        sid = made.json()["id"]
        step = {"step_index": 0, "observation": house.observation("hall0")}
        other = await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-b"))
        assert other.status_code == 403 and error_of(other) == "Forbidden"
        assert "started by another key" in other.json()["detail"]
        own = await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-a"))
        assert own.status_code == 200
        # the refused step left nothing behind: the owner's replay returns its own decision
        again = await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-a"))
        assert again.json() == own.json()
        theirs = await client.post(f"/v1/sessions/{sid}/finish", json={}, headers=_auth("robot-b"))
        assert theirs.status_code == 403 and error_of(theirs) == "Forbidden"
        assert (await client.get(f"/v1/sessions/{sid}", headers=_auth("admin-key"))).json()[
            "status"
        ] == "active"
        unknown = await client.post("/v1/sessions/ses_nope/steps", json=step, headers=_auth("robot-b"))
        assert unknown.status_code == 404
        # an admin may close any session
        closed = await client.post(f"/v1/sessions/{sid}/finish", json={}, headers=_auth("admin-key"))
        assert closed.status_code == 202


async def test_ownership_is_read_from_sql_by_another_api_process(app_factory: AppFactory) -> None:
    """A second app on the same database (another API process) has no owner in memory: it reads created_by."""
    keys = bootstrap_keys("robot-a:robot,robot-b:robot")
    first = app_factory(api_keys=keys)
    async with running(first) as client:
        sid = (
            await client.post("/v1/sessions", json={"instruction": "go"}, headers=_auth("robot-a"))
        ).json()["id"]
    async with running(app_factory(api_keys=keys)) as other:
        step = {"step_index": 0, "observation": house.observation("hall0")}
        refused = await other.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-b"))
        assert refused.status_code == 403
        assert (
            await other.post(f"/v1/sessions/{sid}/steps", json=step, headers=_auth("robot-a"))
        ).status_code == 200


def test_the_keys_the_tools_and_examples_start_servers_with_pass_the_rule() -> None:
    """The benchmark's fleets, the dashboard harness and the compose check start real servers with their keys."""
    from bench.load import LoadConfig
    from bench.load import bootstrap_keys as load_keys
    from tests.dashboard.harness import KEYS as HARNESS
    from tests.deploy.compose_check import UP_ENV

    for keys in (
        load_keys(LoadConfig(fleets=3)),
        ",".join(f"{key}:{role}" for role, key in HARNESS.items()),
        UP_ENV["SEVLN_API_KEYS"],
    ):
        assert len(Settings(_env_file=None, api_keys=keys).keys) >= 3  # type: ignore[call-arg]


def test_require_keys_refuses_to_run_without_keys() -> None:
    with pytest.raises(ValueError) as info:
        Settings(_env_file=None, require_keys=True)  # type: ignore[call-arg]
    assert "SEVLN_REQUIRE_KEYS" in str(info.value) and "SEVLN_API_KEYS" in str(info.value)
    assert Settings(_env_file=None, require_keys=True, api_keys=KEYS).keys  # type: ignore[call-arg]
    assert Settings(_env_file=None).require_keys is False  # type: ignore[call-arg]


async def test_open_mode_says_so_in_the_log_and_to_the_page(
    app_factory: AppFactory, caplog: pytest.LogCaptureFixture
) -> None:
    """Without keys every caller is admin and operator: the start-up log warns, and the overview the dashboard
    reads on load carries `open_mode` for its banner."""
    with caplog.at_level("WARNING", logger="app.bootstrap"):
        async with running(app_factory()) as client:
            overview = (await client.get("/v1/overview")).json()
    assert overview["open_mode"] is True
    warned = [
        r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "open mode" in r.getMessage()
    ]
    assert warned and "admin" in warned[0] and "operator" in warned[0] and "SEVLN_API_KEYS" in warned[0]

    caplog.clear()
    with caplog.at_level("WARNING", logger="app.bootstrap"):
        async with running(app_factory(api_keys=KEYS)) as client:
            keyed = (await client.get("/v1/overview", headers=_auth("viewer-key"))).json()
    assert keyed["open_mode"] is False
    assert not [r for r in caplog.records if "open mode" in r.getMessage()]
