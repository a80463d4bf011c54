"""Limits and hygiene: body limits that hold for chunked uploads, per-key rate limits with 429
and Retry-After, a cap on event streams per key, and open mode answering only loopback clients and names. Real
uvicorn and real WebSockets where only they show the behaviour."""

from __future__ import annotations

import asyncio
import json
import uuid
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest
import websockets
from pydantic import ValidationError

from app.api.rate_limits import RequestRateLimit, parse_limits
from app.settings import Settings
from bench.processes import free_port
from tests import house
from tests.api.served import served
from tests.servers import unavailable
from tests.service import AppFactory, bootstrap_keys, error_of, running, strong_key

# every key is the strong_key of its name (robot-key, ...): SEVLN_API_KEYS refuses short ones
KEYS = bootstrap_keys("robot-key:robot,robot-two:robot,viewer-key:viewer,admin-key:admin")
LIMIT = 64 * 1024


@pytest.fixture
def sql_url_for():  # type: ignore[no-untyped-def]
    """SQLite only: nothing here depends on the SQL backend (the conftest runs app tests on both)."""
    return lambda _var_dir: None


def _auth(key: str) -> dict[str, str]:
    """The header of the key named `key` (a name not in KEYS is an unknown key)."""
    return {"Authorization": f"Bearer {strong_key(key)}"}


# -- body limits -------------------------------------------------------------------------------------------
def _oversized(chunks: int, counter: list[int]) -> AsyncIterator[bytes]:
    """A JSON body of `chunks` × 16 KiB sent without Content-Length; counter[0] counts the chunks taken."""

    async def body() -> AsyncIterator[bytes]:
        yield b'{"instruction": "'
        for _ in range(chunks):
            counter[0] += 1
            yield b"x" * 16 * 1024

    return body()


async def test_a_chunked_body_is_refused_as_soon_as_it_passes_the_limit(app_factory: AppFactory) -> None:
    """httpx's ASGI transport hands the app one chunk per `receive`: the app answers 413 with the error shape
    after taking the chunks that pass the limit, and never the rest of the 64 MiB."""
    taken, chunks = [0], 4096
    async with running(app_factory(max_small_body_bytes=LIMIT)) as client:
        resp = await client.post(
            "/v1/sessions", content=_oversized(chunks, taken), headers={"content-type": "application/json"}
        )
        assert "content-length" not in resp.request.headers
        assert resp.status_code == 413, resp.text
        assert error_of(resp) == "PayloadTooLarge"
        assert resp.json()["detail"] == f"The request body is larger than {LIMIT} bytes."
        # the chunk that passed the limit was the last one read
        prefix, size = len(b'{"instruction": "'), 16 * 1024
        assert prefix + (taken[0] - 1) * size <= LIMIT < prefix + taken[0] * size


async def test_a_chunked_upload_over_real_http_is_cut_short(app_factory: AppFactory) -> None:
    """Over uvicorn (Transfer-Encoding: chunked): the server answers and drops the connection just past the
    limit, while the client still had most of its 64 MiB to send. (The 413 is sent; whether a client that is
    still writing reads it before the connection resets depends on the client: httpx often does not.)"""
    sent, chunks = [0], 4096
    async with (
        served(app_factory(max_small_body_bytes=LIMIT)) as url,
        httpx.AsyncClient(base_url=url) as client,
    ):
        try:
            resp = await client.post(
                "/v1/sessions",
                content=_oversized(chunks, sent),
                headers={"content-type": "application/json"},
                timeout=60,
            )
            assert resp.status_code == 413 and error_of(resp) == "PayloadTooLarge"
        except httpx.TransportError:
            pass  # the server closed the connection under the upload
        assert sent[0] < chunks // 4, (
            f"the client sent {sent[0]} of {chunks} chunks before the server stopped it"
        )
        ok = await client.post("/v1/sessions", json={"instruction": "go to the kitchen"})
        assert ok.status_code == 201


async def test_a_chunked_body_under_the_limit_goes_through(app_factory: AppFactory) -> None:
    async def body() -> AsyncIterator[bytes]:
        for part in (b'{"instruction": ', b'"go to ', b'the kitchen"}'):
            yield part

    async with running(app_factory(max_small_body_bytes=LIMIT)) as client:
        resp = await client.post("/v1/sessions", content=body(), headers={"content-type": "application/json"})
        assert resp.status_code == 201, resp.text
        assert resp.json()["instruction"] == "go to the kitchen"


async def test_the_import_endpoint_refuses_a_chunked_body_over_the_limit(app_factory: AppFactory) -> None:
    """The JSON Lines import reads its body as a stream and counts it against its own limit
    (SEVLN_MAX_IMPORT_BYTES, not the generic body limit): a chunked body over it is a 413 too."""

    async def body() -> AsyncIterator[bytes]:
        for i in range(4 * LIMIT // 900):  # ~4 times the limit
            line = {"id": f"exp_{i}", "landmarks": ["sofa"], "instruction": "walk to the sofa " + "x" * 900}
            yield (json.dumps(line) + "\n").encode()

    async with running(app_factory(max_import_bytes=LIMIT, import_batch=4)) as client:
        resp = await client.post(
            "/v1/experiences/import", content=body(), headers={"content-type": "application/x-ndjson"}
        )
        assert resp.status_code == 413, resp.text
        assert error_of(resp) == "PayloadTooLarge"


# -- rate limits --------------------------------------------------------------------------------------------
async def test_each_key_has_its_own_rate_limit_with_retry_after(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=KEYS, rate_limit="3/minute")) as client:
        for _ in range(3):
            assert (await client.get("/v1/sessions", headers=_auth("robot-key"))).status_code == 200
        refused = await client.get("/v1/sessions", headers=_auth("robot-key"))
        assert refused.status_code == 429
        assert error_of(refused) == "TooManyRequests"
        assert 1 <= int(refused.headers["retry-after"]) <= 60
        assert "3 per 1 minute" in refused.json()["detail"]
        # a refused request did no work: a POST is refused the same way and creates nothing
        made = await client.post(
            "/v1/sessions", json={"instruction": "go to the kitchen"}, headers=_auth("robot-key")
        )
        assert made.status_code == 429
        # another key, and the probes, are not affected
        assert (await client.get("/v1/sessions", headers=_auth("robot-two"))).status_code == 200
        page = (await client.get("/v1/sessions", headers=_auth("robot-two"))).json()
        assert page["items"] == []
        for _ in range(5):
            assert (await client.get("/healthz")).status_code == 200


async def test_an_address_guessing_keys_is_refused_whatever_key_it_tries(app_factory: AppFactory) -> None:
    app = app_factory(api_keys=KEYS, auth_failure_limit="3/minute")
    async with running(app) as guesser:
        other = httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app, client=("10.0.0.9", 4000)), base_url="http://test"
        )
        async with other:
            for i in range(3):  # a new key each time: the per-key limit never sees the same one twice
                resp = await guesser.get("/v1/sessions", headers=_auth(f"guess-{i}"))
                assert resp.status_code == 401
            refused = await guesser.get("/v1/sessions", headers=_auth("guess-3"))
            assert refused.status_code == 429 and error_of(refused) == "TooManyRequests"
            assert 1 <= int(refused.headers["retry-after"]) <= 60
            assert "unknown key from this address" in refused.json()["detail"]
            # a valid key from the locked address keeps working (robots behind one NAT do not lock each other
            # out); an unknown or missing one stays refused until the window ends; probes still answer
            assert (await guesser.get("/v1/sessions", headers=_auth("robot-key"))).status_code == 200
            assert (await guesser.get("/v1/sessions")).status_code == 429
            assert (await guesser.get("/healthz")).status_code == 200
            # another address with good keys is not affected, and its successes count for nothing
            for _ in range(5):
                assert (await other.get("/v1/sessions", headers=_auth("robot-key"))).status_code == 200
    with pytest.raises(ValidationError, match="SEVLN_AUTH_FAILURE_LIMIT must look like"):
        Settings(_env_file=None, auth_failure_limit="many")  # type: ignore[call-arg]
    assert Settings(_env_file=None).auth_failure_limit == "60/minute"  # type: ignore[call-arg]


async def test_open_mode_limits_per_client_address(app_factory: AppFactory) -> None:
    app = app_factory(rate_limit="2/minute")
    async with running(app) as first:
        other = httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app, client=("127.0.0.2", 4000)), base_url="http://test"
        )
        async with other:
            assert (await first.get("/v1/sessions")).status_code == 200
            assert (await first.get("/v1/sessions")).status_code == 200
            assert (await first.get("/v1/sessions")).status_code == 429
            assert (await other.get("/v1/sessions")).status_code == 200


async def test_rate_limit_off_and_bad_values(app_factory: AppFactory, var_dir: Path) -> None:
    assert parse_limits("off") == [] and parse_limits("") == []
    assert [str(i) for i in parse_limits("20/second;1000/hour")] == ["20 per 1 second", "1000 per 1 hour"]
    with pytest.raises(ValidationError, match="SEVLN_RATE_LIMIT must look like"):
        Settings(_env_file=None, rate_limit="lots")  # type: ignore[call-arg]
    async with running(app_factory(rate_limit="off")) as client:
        for _ in range(30):
            assert (await client.get("/v1/sessions")).status_code == 200


def _redis_url() -> str | None:
    import redis

    url = "redis://127.0.0.1:6379/0"
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1).ping()
    except redis.exceptions.RedisError:
        return None
    return url


async def test_two_processes_share_the_limit_through_redis() -> None:
    url = _redis_url()
    if url is None:
        unavailable("Redis is not running at 127.0.0.1:6379")
    bucket = f"key:test-{uuid.uuid4().hex}"
    one, two = (RequestRateLimit(parse_limits("4/minute"), redis_url=url) for _ in range(2))
    assert [await one.retry_after(bucket) for _ in range(2)] == [None, None]
    assert [await two.retry_after(bucket) for _ in range(2)] == [None, None]
    wait = await one.retry_after(bucket)
    assert wait is not None and 1 <= wait <= 60
    assert await two.retry_after(bucket) is not None


async def test_a_redis_outage_falls_back_to_counting_in_memory() -> None:
    """The rate limit store down never fails a request: the process counts by itself meanwhile."""
    dead = f"redis://127.0.0.1:{free_port()}/0"
    limit = RequestRateLimit(parse_limits("2/minute"), redis_url=dead)
    assert await limit.retry_after("key:a") is None
    assert await limit.retry_after("key:a") is None
    assert await limit.retry_after("key:a") is not None


# -- event streams per key -----------------------------------------------------------------------------------
async def test_event_streams_are_capped_per_key(app_factory: AppFactory) -> None:
    app = app_factory(api_keys=KEYS, ws_max_per_key=2)
    async with served(app) as url:
        ws_url = url.replace("http://", "ws://") + "/v1/events?token="
        first = await websockets.connect(ws_url + strong_key("viewer-key"))
        second = await websockets.connect(ws_url + strong_key("viewer-key"))
        third = await websockets.connect(ws_url + strong_key("viewer-key"))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await asyncio.wait_for(third.recv(), timeout=10)
        assert closed.value.rcvd is not None
        assert closed.value.rcvd.code == 4429
        assert "too many event streams for this key (at most 2)" in closed.value.rcvd.reason
        # another key has its own cap; a closed stream frees its place
        admin = await websockets.connect(ws_url + strong_key("admin-key"))
        await first.close()
        for _ in range(100):
            if app.state.streams.open_for("key:" + _fp(strong_key("viewer-key"))) < 2:
                break
            await asyncio.sleep(0.05)
        again = await websockets.connect(ws_url + strong_key("viewer-key"))
        async with httpx.AsyncClient(base_url=url, headers=_auth("robot-key")) as robot:
            made = await robot.post("/v1/sessions", json={"instruction": house.INSTRUCTION})
            assert made.status_code == 201
        for ws in (second, again, admin):
            event = json.loads(await asyncio.wait_for(ws.recv(), timeout=10))
            assert event["type"] == "session.created"
        for ws in (second, again, admin):
            await ws.close()


def _fp(key: str) -> str:
    from app.services.principal import fingerprint

    return fingerprint(key)


# -- open mode: loopback only ------------------------------------------------------------------------------
async def test_open_mode_refuses_a_client_that_is_not_loopback(app_factory: AppFactory) -> None:
    app = app_factory()
    transport = httpx.ASGITransport(app=app, client=("203.0.113.9", 5000))
    async with running(app) as local, httpx.AsyncClient(transport=transport, base_url="http://test") as far:
        refused = await far.get("/v1/sessions")
        assert refused.status_code == 403 and error_of(refused) == "Forbidden"
        assert "203.0.113.9 is not loopback" in refused.json()["detail"]
        assert (await far.post("/v1/sessions", json={"instruction": "go"})).status_code == 403
        assert (await local.get("/v1/sessions")).status_code == 200


async def test_with_keys_other_machines_may_call(app_factory: AppFactory) -> None:
    app = app_factory(api_keys=KEYS)
    transport = httpx.ASGITransport(app=app, client=("203.0.113.9", 5000))
    async with running(app), httpx.AsyncClient(transport=transport, base_url="http://sevln.example") as far:
        assert (await far.get("/v1/sessions", headers=_auth("viewer-key"))).status_code == 200


async def test_open_mode_refuses_a_client_forwarded_by_a_same_host_proxy(app_factory: AppFactory) -> None:
    """A proxy on this machine (nginx on 127.0.0.1) forwards the real client; uvicorn trusts 127.0.0.1's
    X-Forwarded-For and puts that client in the scope, which is what the guard checks."""
    async with served(app_factory()) as url, httpx.AsyncClient(base_url=url) as client:
        proxied = await client.get("/v1/sessions", headers={"X-Forwarded-For": "198.51.100.7"})
        assert proxied.status_code == 403 and "198.51.100.7 is not loopback" in proxied.json()["detail"]
        assert (await client.get("/v1/sessions")).status_code == 200


async def test_open_mode_refuses_a_dns_rebinding_host(app_factory: AppFactory) -> None:
    app = app_factory()
    async with (
        running(app),
        httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://evil.example:8000"
        ) as rebound,
    ):
        refused = await rebound.get("/v1/sessions")
        assert refused.status_code == 403 and "the Host 'evil.example:8000'" in refused.json()["detail"]
        crossed = await rebound.get(
            "/v1/sessions", headers={"Host": "127.0.0.1:8000", "Origin": "http://evil.example"}
        )
        assert crossed.status_code == 403 and "the Origin 'http://evil.example'" in crossed.json()["detail"]
        sandboxed = await rebound.get("/v1/sessions", headers={"Host": "127.0.0.1:8000", "Origin": "null"})
        assert sandboxed.status_code == 403  # a sandboxed frame of any site sends Origin: null
        for host in ("localhost:8000", "127.0.0.1", "[::1]:8000", "app.localhost"):
            assert (await rebound.get("/v1/sessions", headers={"Host": host})).status_code == 200, host


async def test_open_mode_refuses_a_cross_site_websocket(app_factory: AppFactory) -> None:
    """A page on evil.example opening ws://127.0.0.1:…/v1/events in the robot's browser sends its Origin."""
    async with served(app_factory()) as url:
        ws_url = url.replace("http://", "ws://") + "/v1/events"
        with pytest.raises(websockets.InvalidStatus) as refused:
            await websockets.connect(ws_url, origin=websockets.Origin("http://evil.example"))
        assert refused.value.response.status_code == 403
        rebound = url.replace("http://127.0.0.1", "ws://localhost") + "/v1/events"
        async with websockets.connect(rebound, origin=websockets.Origin(url)) as ws:
            async with httpx.AsyncClient(base_url=url) as client:
                assert (await client.post("/v1/sessions", json={"instruction": "go"})).status_code == 201
            event = json.loads(await asyncio.wait_for(ws.recv(), timeout=10))
            assert event["type"] == "session.created"


def test_loopback_names_and_addresses() -> None:
    from app.api.middleware import is_loopback_address, is_loopback_name

    for host in ("127.0.0.1", "127.8.9.10", "::1", "[::1]", "::ffff:127.0.0.1", "localhost"):
        assert is_loopback_address(host), host
    for host in ("10.0.0.1", "::ffff:10.0.0.1", "203.0.113.9", "2001:db8::1", "localhost.evil.example", ""):
        assert not is_loopback_address(host), host
    for name in ("LOCALHOST.", "app.localhost", "127.0.0.1", "[::1]", "testserver", "bench.test"):
        assert is_loopback_name(name), name
    for name in ("localhost.evil.example", "evil.example", "10.0.0.5", "[2001:db8::1]", "test.example", ""):
        assert not is_loopback_name(name), name


# -- authentication before the body -------------------------------------------------------------------------
async def test_a_keyless_body_is_refused_before_a_byte_of_it_is_read(app_factory: AppFactory) -> None:
    """A 29 MB step with no key, or a bad one, is answered 401 from its headers: the app never pulls a chunk of
    the body (so nothing is parsed), and says so by closing the connection it did not drain."""

    async def body(taken: list[int]) -> AsyncIterator[bytes]:
        for _ in range(29 * 64):
            taken[0] += 1
            yield b"x" * 16 * 1024

    for headers in ({}, _auth("guess")):
        taken = [0]
        async with running(app_factory(api_keys=KEYS)) as client:
            resp = await client.post(
                "/v1/sessions/ses_x/steps",
                content=body(taken),
                headers={**headers, "content-type": "application/json"},
            )
            assert resp.status_code == 401 and error_of(resp) == "Unauthorized", resp.text
            assert resp.headers["www-authenticate"] == "Bearer" and resp.headers["connection"] == "close"
            assert taken[0] == 0
            wanted = "The API key is not valid." if headers else "An API key is required"
            assert resp.json()["detail"].startswith(wanted)


async def test_body_limits_are_per_route_small_unless_the_route_carries_observations_or_graphs(
    app_factory: AppFactory,
) -> None:
    big = {"instruction": "go to the kitchen", "metadata": {}, "external_id": "x" * 10, "pad": "y" * 200_000}
    async with running(app_factory(max_small_body_bytes=100_000, max_body_bytes=1_000_000)) as client:
        small = await client.post("/v1/sessions", json=big)
        assert small.status_code == 413 and "larger than 100000 bytes" in small.json()["detail"]
        made = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()
        # a step may be larger: this one passes the body limit and is judged by its schema instead
        step = {"step_index": 0, "observation": house.observation("hall0"), "pad": "y" * 200_000}
        stepped = await client.post(f"/v1/sessions/{made['id']}/steps", json=step)
        assert stepped.status_code == 200, stepped.text
        graph = house.environment()
        graph["nodes"][0]["pad"] = "y" * 200_000
        put = await client.put("/v1/environments/big", json=graph)
        assert put.status_code in (201, 422), put.text  # not a 413
        huge = {"step_index": 1, "observation": house.observation("hall0"), "pad": "y" * 1_000_001}
        assert (await client.post(f"/v1/sessions/{made['id']}/steps", json=huge)).status_code == 413


async def test_websocket_guesses_count_and_a_valid_key_keeps_working_from_a_locked_address(
    app_factory: AppFactory,
) -> None:
    app = app_factory(api_keys=KEYS, auth_failure_limit="3/minute")
    async with served(app) as url:
        ws_url = url.replace("http://", "ws://") + "/v1/events?token="
        for i in range(3):  # bad handshakes count like bad HTTP keys (closed before accepting: a 403)
            with pytest.raises(websockets.InvalidStatus) as bad:
                await websockets.connect(ws_url + strong_key(f"guess-{i}"))
            assert bad.value.response.status_code == 403
        async with httpx.AsyncClient(base_url=url) as client:
            locked = await client.get("/v1/sessions", headers=_auth("guess-http"))
            assert locked.status_code == 429 and "unknown key from this address" in locked.json()["detail"]
            assert (await client.get("/v1/sessions", headers=_auth("robot-key"))).status_code == 200
        refused = await websockets.connect(ws_url + strong_key("guess-ws"))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await asyncio.wait_for(refused.recv(), timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 4429
        assert "unknown key from this address" in closed.value.rcvd.reason
        good = await websockets.connect(ws_url + strong_key("viewer-key"))
        async with httpx.AsyncClient(base_url=url, headers=_auth("robot-key")) as robot:
            assert (
                await robot.post("/v1/sessions", json={"instruction": house.INSTRUCTION})
            ).status_code == 201
        event = json.loads(await asyncio.wait_for(good.recv(), timeout=10))
        assert event["type"] == "session.created"
        await good.close()


async def test_a_key_store_that_fails_is_a_503_to_retry_never_a_500(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(app_factory(api_keys=KEYS)) as client:
        fleets = client._transport.app.state.resources.fleets  # type: ignore[attr-defined]

        async def down(_token: str) -> None:
            raise ConnectionError("database is down")

        monkeypatch.setattr(fleets, "authenticate", down)
        resp = await client.post("/v1/sessions", json={"instruction": "go"}, headers=_auth("robot-key"))
        assert resp.status_code == 503 and error_of(resp) == "Unavailable"
        assert resp.headers["retry-after"] == "2" and "key store is unavailable" in resp.json()["detail"]
