"""GET /v1/overview and /v1/overview/sessions over the real app (SQLite and PostgreSQL), and the dashboard's
static files: gzip, cache headers, the import map, the CSP."""

from __future__ import annotations

import gzip
import json
import re
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import numpy as np
import pytest

from app.services.overview.service import OverviewService, _evolution, percentile
from app.services.principal import OPEN
from app.sim.synthetic import SyntheticWorld
from tests.robot import drive, register
from tests.service import AppFactory, bootstrap_keys, error_of, resources_of, running, strong_key, wait_job

WORLD = SyntheticWorld(seed=5, houses=2)
KEYS = bootstrap_keys("robot-secret:robot,viewer-secret:viewer,admin-secret:admin")


async def _episode(
    client: httpx.AsyncClient, index: int, finish: dict[str, Any] | None = None
) -> dict[str, Any]:
    episode = WORLD.episodes("synthetic:test")[index]
    # without a finish body of its own: a task, scored by the server (its experience lands active)
    session, steps, _ = await drive(client, WORLD, episode, task=finish is None)
    body = finish if finish is not None else {}
    done = (await client.post(f"/v1/sessions/{session['id']}/finish", json=body)).json()
    if done["reflection_job"]:
        await wait_job(client, done["reflection_job"]["id"])
    return {"session": session, "steps": steps, "finish": done}


async def test_overview_counts_the_load_the_backlog_the_store_and_the_curve(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        for scan in WORLD.scans():
            await register(client, WORLD, scan)
        first = await _episode(client, 0)
        second = await _episode(client, 1)
        episode = WORLD.episodes("synthetic:test")[2]
        live = (await client.post("/v1/sessions", json={"instruction": episode.instruction})).json()
        obs = WORLD.observe(episode.scan, episode.start, episode.heading).model_dump(mode="json")
        live_step = await client.post(
            f"/v1/sessions/{live['id']}/steps", json={"step_index": 0, "observation": obs}
        )

        resp = await client.get("/v1/overview")
        assert resp.status_code == 200, resp.text
        o = resp.json()
        steps = len(first["steps"]) + len(second["steps"]) + 1
        assert o["caller"] == {"role": "admin", "actor": "admin:open", "fleet_id": "default"}
        assert o["sessions"] == {"active": 1, "stopped": 0, "finished": 2, "total": 3}
        assert o["active_robots"] == 1
        assert o["steps"]["count"] == steps and not o["steps"]["sampled"]
        assert o["steps"]["per_s"] == round(steps / 60.0, 3)
        timings = [
            s["server_timing"]["total_ms"] for s in [*first["steps"], *second["steps"], live_step.json()]
        ]
        lat = o["steps"]["latency_ms"]
        # every step's own server timing, through numpy's linear percentile (the benchmark's definition)
        assert lat["p50"] == pytest.approx(float(np.percentile(timings, 50)), abs=0.01)
        assert lat["p99"] == pytest.approx(float(np.percentile(timings, 99)), abs=0.01)
        assert min(timings) <= lat["p50"] <= lat["p99"] <= max(timings)
        assert o["steps"]["overhead_ms"]["p50"] <= lat["p50"]
        assert sum(b["steps"] for b in o["series"]["buckets"]) == steps
        assert o["reflection"] == {
            "queued": 0,
            "running": 0,
            "done": 2,
            "failed": 0,
            "backlog": 0,
            "oldest_queued_at": None,
        }
        assert o["experiences"] == {"active": 2, "quarantined": 0, "archived": 0, "total": 2}
        points = o["evolution"]["points"]
        srs = [first["finish"]["metrics"]["sr"], second["finish"]["metrics"]["sr"]]
        assert [p["session_id"] for p in points] == [first["session"]["id"], second["session"]["id"]]
        assert [p["experiences"] for p in points] == [
            0,
            1,
        ]  # the first reflection wrote before the 2nd finish
        assert [p["n"] for p in points] == [1, 2]
        assert points[1]["rolling_sr"] == round(sum(srs) / 2, 6)
        events = await resources_of(client).events.latest_id()
        assert o["latest_event_id"] == events

        later = await OverviewService(db=resources_of(client).db).overview(
            OPEN, window_s=60, evolution_window=20, now=datetime.now(UTC) + timedelta(hours=2)
        )
        assert later.steps.count == 0 and later.active_robots == 0 and later.steps.per_s == 0
        assert later.steps.latency_ms.p50 is None and len(later.evolution.points) == 2


async def test_session_summaries_newest_first_with_filters(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        for scan in WORLD.scans():
            await register(client, WORLD, scan)
        ok = await _episode(client, 0)
        failed = await _episode(client, 3, finish={"feedback": {"success": False, "comment": "wrong room"}})
        body = await client.get("/v1/overview/sessions")
        assert body.status_code == 200
        page = body.json()
        assert [s["id"] for s in page["items"]] == [failed["session"]["id"], ok["session"]["id"]]
        first = page["items"][1]
        last_step = ok["steps"][-1]
        assert first["current"]["step_index"] == len(ok["steps"]) - 1
        assert first["current"]["action"] == last_step["action"] and first["current"]["done"] is True
        assert first["reference_path"] == WORLD.episodes("synthetic:test")[0].path
        assert first["reflection_job"]["status"] == "done" and first["reflection_job"]["experience_ids"]
        assert first["step_count"] == len(ok["steps"]) and first["created_by"] == "admin:open"
        assert page["latest_event_id"] == await resources_of(client).events.latest_id()

        one = (await client.get("/v1/overview/sessions", params={"limit": 1})).json()
        assert [s["id"] for s in one["items"]] == [failed["session"]["id"]] and one["next_cursor"]
        rest = (
            await client.get("/v1/overview/sessions", params={"limit": 1, "cursor": one["next_cursor"]})
        ).json()
        assert [s["id"] for s in rest["items"]] == [ok["session"]["id"]] and rest["next_cursor"] is None

        bad = (await client.get("/v1/overview/sessions", params={"outcome": "failed"})).json()["items"]
        expected = {failed["session"]["id"]} | (
            {ok["session"]["id"]} if ok["finish"]["metrics"]["sr"] == 0 else set()
        )
        assert {s["id"] for s in bad} == expected
        scan = WORLD.episodes("synthetic:test")[0].scan
        by_env = (await client.get("/v1/overview/sessions", params={"environment_id": scan})).json()["items"]
        assert ok["session"]["id"] in {s["id"] for s in by_env}
        assert all(s["environment_id"] == scan for s in by_env)
        named = await client.get(f"/v1/overview/sessions?session_id={ok['session']['id']}&session_id=nope")
        assert [s["id"] for s in named.json()["items"]] == [ok["session"]["id"]]
        active = (await client.get("/v1/overview/sessions", params={"status": "active"})).json()
        assert active["items"] == []

        one_summary = await client.get(f"/v1/overview/sessions/{ok['session']['id']}")
        assert one_summary.json() == first
        missing = await client.get("/v1/overview/sessions/ses_missing")
        assert missing.status_code == 404 and error_of(missing) == "NotFound"
        wrong = await client.get("/v1/overview/sessions", params={"cursor": "nonsense"})
        assert wrong.status_code == 422 and error_of(wrong) == "ValidationError"


async def test_overview_needs_a_viewer_key(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=KEYS)) as client:
        none = await client.get("/v1/overview")
        assert none.status_code == 401 and error_of(none) == "Unauthorized"
        robot = await client.get(
            "/v1/overview", headers={"Authorization": f"Bearer {strong_key('robot-secret')}"}
        )
        assert robot.status_code == 403 and "robot role" in robot.json()["detail"]
        robot_list = await client.get(
            "/v1/overview/sessions", headers={"Authorization": f"Bearer {strong_key('robot-secret')}"}
        )
        assert robot_list.status_code == 403
        viewer = await client.get(
            "/v1/overview", headers={"Authorization": f"Bearer {strong_key('viewer-secret')}"}
        )
        assert viewer.status_code == 200 and viewer.json()["caller"]["role"] == "viewer"
        assert re.fullmatch(r"viewer:[0-9a-f]{10}", viewer.json()["caller"]["actor"])
        # the page itself needs no key: it asks for one and then reads the API with it
        assert (await client.get("/dashboard/")).status_code == 200


def test_percentile_is_numpys_linear_definition_as_in_the_benchmark() -> None:
    from bench.distribution import distribution

    assert percentile([], 50) is None
    assert percentile([5.0], 99) == 5.0
    values = [float(v) for v in range(1, 101)]
    assert (
        percentile(values, 50) == 50.5 and percentile(values, 99) == 99.01 and percentile(values, 100) == 100
    )
    assert percentile(values, 99) == distribution(values)["p99"]


def test_store_size_of_each_point_undoes_later_changes() -> None:
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    at = [t0 + timedelta(seconds=s) for s in range(10)]
    finished = [
        ("s3", at[7], {"metrics": {"sr": 1.0}}),
        ("s2", at[5], {"metrics": {"sr": 0.0}}),
        ("s1", at[2], {"metrics": {"sr": 1.0, "spl": 0.5}}),
    ]  # newest first, as read
    changes = [(at[8], 1), (at[6], -1), (at[4], 1), (at[3], 1)]  # newest first: +1 after s3, a delete, ...
    curve = _evolution(finished, changes, True, total=10, window=2)
    assert [p.session_id for p in curve.points] == ["s1", "s2", "s3"]
    assert [p.experiences for p in curve.points] == [10 - 1 + 1 - 1 - 1, 10 - 1 + 1, 10 - 1]
    assert [p.rolling_sr for p in curve.points] == [1.0, 0.5, 0.5]
    assert curve.points[0].rolling_spl == 0.5 and curve.points[2].rolling_spl is None
    cut = _evolution(finished, changes[:2], False, total=10, window=2)
    assert [p.session_id for p in cut.points] == ["s3"]  # older points: the history read does not reach them


# -- the page and its files ----------------------------------------------------------------------------------


async def test_dashboard_files_are_compressed_cached_and_versioned(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        redirect = await client.get("/dashboard")
        assert redirect.status_code == 308 and redirect.headers["location"] == "/dashboard/"
        page = await client.get("/dashboard/", headers={"Accept-Encoding": "gzip"})
        assert page.status_code == 200 and page.headers["content-encoding"] == "gzip"
        assert page.headers["cache-control"] == "no-cache" and page.headers["etag"]
        csp = page.headers["content-security-policy"]
        assert "script-src 'self' 'sha256-" in csp and "frame-ancestors 'none'" in csp
        html = page.text
        importmap = json.loads(re.search(r'<script type="importmap">(.*?)</script>', html, re.S)[1])
        urls = re.findall(r'(?:src|href)="(/dashboard/static/[^"]+)"', html) + list(
            importmap["imports"].values()
        )
        assert any("/js/main.js?v=" in u for u in urls) and any("/css/dashboard.css?v=" in u for u in urls)
        first_load = len(page.content)  # httpx decodes; measure the compressed bytes below instead
        compressed = 0
        for url in urls:
            resp = await client.get(url, headers={"Accept-Encoding": "gzip"})
            assert resp.status_code == 200, url
            assert resp.headers["cache-control"] == "public, max-age=31536000, immutable", url
            raw = await client.get(url, headers={"Accept-Encoding": "identity"})
            assert raw.headers.get("content-encoding") is None and raw.content == resp.content
            if resp.headers.get("content-encoding") == "gzip":
                compressed += len(gzip.compress(resp.content, 9))
            else:
                compressed += len(resp.content)
        assert first_load > 0 and compressed < 300_000  # every file the page could load, all together
        name = urls[0].split("?")[0]
        plain = await client.get(name)
        assert plain.headers["cache-control"] == "no-cache"
        again = await client.get(name, headers={"If-None-Match": plain.headers["etag"]})
        assert again.status_code == 304 and again.content == b""
        for missing in ("/dashboard/static/nope.js", "/dashboard/static/../api/dashboard.py"):
            resp = await client.get(missing)
            assert resp.status_code == 404 and error_of(resp) == "NotFound"
        assert "/dashboard/" not in (await client.get("/openapi.json")).text
