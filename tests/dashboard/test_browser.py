"""The dashboard in a real headless Chromium against a real server (uvicorn on a free port, SQLite + Chroma,
keys for each role) with robots driving synthetic episodes over HTTP."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.services.principal import fingerprint
from tests.dashboard.harness import KEYS, Robots, Server, Stepper, run_axe, sign_in
from tests.servers import import_or_unavailable

pytestmark = pytest.mark.slow  # slow: real processes, a browser or real stores, seconds each

expect = import_or_unavailable(
    "playwright.sync_api", "the playwright package is not installed (pip install -e '.[dev]')"
).expect


def _steps_shown(page: Any) -> list[int]:
    return [int(x) for x in page.locator("#steps > li").evaluate_all("els => els.map(e => e.dataset.step)")]


def _wait_steps(page: Any, n: int) -> None:
    page.wait_for_function(f"() => document.querySelectorAll('#steps > li').length >= {n}")


def _visit_order(page: Any) -> list[str]:
    return page.locator("#visit-order > li").evaluate_all("els => els.map(e => e.dataset.vp)")


def _drop_streams(page: Any) -> None:
    page.evaluate("() => window.__sockets.forEach(s => s.readyState <= 1 && s.close())")


def test_a_session_live_from_the_list_to_its_reflection(server: Server, robots: Robots, page: Any) -> None:
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    sign_in(page, server.url, KEYS["viewer"])
    episode = robots.episodes(8)[5]
    bot = Stepper(robots, episode, metadata={"robot": "r-live"})

    row = page.locator(f'#sessions-table tr[data-session="{bot.id}"]')
    row.wait_for()  # appears live, without a reload
    expect(row).to_contain_text("active")
    expect(row).to_contain_text(f"r-live · robot:{fingerprint(KEYS['robot'])}")  # read from the API meanwhile
    first = bot.step()
    expect(row.locator("td").nth(4)).to_have_text("1")
    expect(row).to_contain_text(f"step 0: {_action(first)}")

    row.get_by_role("link").click()
    page.wait_for_url(re.compile(f"#/sessions/{bot.id}$"))
    _wait_steps(page, 1)
    for _ in range(2):
        bot.step()
    _wait_steps(page, 3)
    assert _steps_shown(page) == [0, 1, 2]
    thinking = page.locator("#steps > li .thinking").all_inner_texts()
    assert [t.removeprefix("Thinking").strip() for t in thinking] == [s["thinking"] for s in bot.steps]
    page.wait_for_function("() => document.querySelectorAll('#visit-order > li').length === 3")
    assert _visit_order(page) == bot.trajectory[:3]
    current = page.locator("svg.map g.node.current")
    assert current.get_attribute("data-vp") == bot.trajectory[2]
    svg_order = page.locator("svg.map g.visited g.node").evaluate_all(
        "els => els.map(e => [Number(e.dataset.order), e.dataset.vp]).sort((a, b) => a[0] - b[0]).map(x => x[1])"
    )
    assert svg_order == list(dict.fromkeys(bot.trajectory[:3]))

    # reload mid-session: the replay from after_seq=0 rebuilds every step once
    page.reload()
    _wait_steps(page, 3)
    bot.step()
    _wait_steps(page, 4)
    assert _steps_shown(page) == [0, 1, 2, 3]

    # a dropped connection resumes from the last seq: steps taken meanwhile arrive once, in order
    opened = len(sockets)
    _drop_streams(page)
    while not bot.done and len(bot.steps) < 6:
        bot.step()
    _wait_steps(page, len(bot.steps))
    assert _steps_shown(page) == list(range(len(bot.steps)))
    assert len(sockets) > opened and re.search(r"after_seq=([1-9]\d*)", sockets[-1]), sockets
    while not bot.done:
        bot.step()
    _wait_steps(page, len(bot.steps))
    assert _steps_shown(page) == list(range(len(bot.steps)))
    thinking = page.locator("#steps > li .thinking").all_inner_texts()
    assert [t.removeprefix("Thinking").strip() for t in thinking] == [s["thinking"] for s in bot.steps]

    finish = bot.finish()
    job_id = finish["reflection_job"]["id"]
    page.locator("#reflection .written").first.wait_for(timeout=60_000)
    job = robots.run(robots.client.get(f"/v1/jobs/{job_id}")).json()
    assert job["status"] == "done"
    assert page.locator("#reflection .job-status").inner_text() == "done"
    (exp_id,) = job["result"]["experience_ids"]
    assert page.locator("#reflection .written a").inner_text() == exp_id
    with server.client("viewer") as api:
        exp = api.get(f"/v1/experiences/{exp_id}").json()
    page.wait_for_function("() => !document.querySelector('#reflection').textContent.includes('Reading it')")
    text = page.locator("#reflection").inner_text()
    if exp["revised"]:
        assert f"First wrong step: {exp['revised']['step_index']}" in text
        assert exp["revised"]["thinking"] in text
        assert page.locator(f'#steps > li.wrong[data-step="{exp["revised"]["step_index"]}"]').count() == 1
    else:
        assert "Every decision was judged reasonable" in text
    lessons = exp["lessons"]
    assert lessons  # a finish with the reference path judges every step
    for lesson in (x for x in lessons if x["kind"] != "option"):
        assert f"For '{lesson['goal']}'" in text
    options = [x for x in lessons if x["kind"] == "option"]
    right = sum(x["verdict"] == "the_way" for x in options)
    assert f"{len(options)} option judgments ({right} the way)" in text
    metrics = page.locator("#metrics").inner_text()
    assert f"{finish['metrics']['sr']:.3f}" in metrics and "SPL" in metrics
    page.locator("svg.map polyline.reference").wait_for()

    # replay with the slider, by keyboard
    slider = page.locator("#step-slider")
    slider.focus()
    page.keyboard.press("Home")
    page.keyboard.press("ArrowRight")
    expect(page.locator("#step-out")).to_have_text(f"step 1 of {len(bot.steps) - 1}")
    assert _visit_order(page) == bot.trajectory[:2]
    expect(page.locator("#steps > li.selected")).to_have_attribute("data-step", "1")
    assert not page.locator("#follow").is_checked()


def _action(step: dict[str, Any]) -> str:
    action = step["action"]
    return f"move → {action['viewpoint_id']}" if action["type"] == "move" else "stop"


def _experience(server: Server, robots: Robots, index: int) -> dict[str, Any]:
    _session, job = robots.episode(robots.episodes(8)[index])
    (exp_id,) = job["result"]["experience_ids"]
    with server.client("admin") as api:
        return api.get(f"/v1/experiences/{exp_id}").json()


def test_console_quarantines_approves_and_explains_a_version_conflict(
    server: Server, robots: Robots, page: Any
) -> None:
    exp = _experience(server, robots, 0)
    actor = f"admin:{fingerprint(KEYS['admin'])}"
    sign_in(page, server.url, KEYS["admin"], "#/experiences")
    row = page.locator(f'#experiences-table tr[data-experience="{exp["id"]}"]')
    row.get_by_role("button", name="Quarantine").click()
    page.locator(f'tr[data-experience="{exp["id"]}"][data-status="quarantined"]').wait_for()
    assert server.sql("SELECT status, version FROM experiences WHERE id = ?", exp["id"]) == [
        ("quarantined", exp["version"] + 1)
    ]
    last = server.sql(
        "SELECT action, actor, version FROM experience_history WHERE experience_id = ? ORDER BY id DESC LIMIT 1",
        exp["id"],
    )
    assert last == [("status", actor, exp["version"] + 1)]

    page.get_by_role("button", name="Awaiting approval").click()
    queued = page.locator(f'#experiences-table tr[data-experience="{exp["id"]}"]')
    queued.wait_for()
    assert page.locator("#experiences-table tbody tr").evaluate_all(
        "rows => rows.every(r => r.dataset.status === 'quarantined')"
    )
    queued.get_by_role("button", name="Approve").click()
    page.locator(f'tr[data-experience="{exp["id"]}"]').wait_for(state="detached")
    assert server.sql("SELECT status FROM experiences WHERE id = ?", exp["id"]) == [("active",)]

    # the record, then someone else's edit, then ours: refused, and said in words
    page.goto(f"{server.url}/dashboard/#/experiences/{exp['id']}")
    page.locator("#history tbody tr").nth(2).wait_for()
    history = page.locator("#history").inner_text()
    assert actor in history and "active → quarantined" in history and "quarantined → active" in history
    with server.client("admin") as api:
        now = api.get(f"/v1/experiences/{exp['id']}").json()
        resp = api.patch(
            f"/v1/experiences/{exp['id']}", json={"landmarks": ["elsewhere"], "version": now["version"]}
        )
        assert resp.status_code == 200
    page.get_by_role("button", name="Archive").click()
    alert = page.locator("[role=alert]:not([hidden])")
    alert.wait_for()
    assert "Someone changed this experience after you opened it" in alert.inner_text()
    assert "VersionMismatch" not in alert.inner_text() or "version" in alert.inner_text()
    assert server.sql("SELECT status FROM experiences WHERE id = ?", exp["id"]) == [("active",)]

    page.reload()
    page.locator("#edit-landmarks").wait_for()
    assert page.locator("#edit-landmarks").input_value() == "elsewhere"
    page.locator("#edit-landmarks").fill("sofa, kitchen door")
    page.get_by_role("button", name="Save changes").click()
    page.get_by_text("Saved: version").wait_for()
    stored = server.sql("SELECT body FROM experiences WHERE id = ?", exp["id"])[0][0]
    assert json.loads(stored)["landmarks"] == ["sofa", "kitchen door"]


def test_console_searches_exports_and_imports_with_progress(
    server: Server, robots: Robots, page: Any, tmp_path: Path
) -> None:
    exp = _experience(server, robots, 1)
    sign_in(page, server.url, KEYS["admin"], "#/experiences")
    page.get_by_label("Search text").fill(exp["instruction"])
    page.get_by_role("button", name="Search", exact=True).click()
    expect(page.locator("#list-h")).to_have_text("Search results")
    hit = page.locator(f'#experiences-table tr[data-experience="{exp["id"]}"]')
    expect(hit).to_contain_text(exp["instruction"][:40])
    expect(page.locator("#experiences-table thead")).to_contain_text("Similarity")
    page.get_by_label("Landmark", exact=True).fill(exp["landmarks"][0])
    page.get_by_role("button", name="Apply filters").click()
    page.wait_for_function("() => document.querySelector('#list-h').textContent === 'Experiences'")
    listed = page.locator("#experiences-table tbody tr").evaluate_all(
        "rows => rows.map(r => r.dataset.experience)"
    )
    with server.client("admin") as api:
        expected = api.get("/v1/experiences", params={"landmark": exp["landmarks"][0], "limit": 50}).json()
    assert listed == [e["id"] for e in expected["items"]]

    with page.expect_download() as download:
        page.get_by_role("button", name="Export JSON Lines").click()
    lines = Path(download.value.path()).read_text().splitlines()
    assert [json.loads(line)["id"] for line in lines] == [e["id"] for e in expected["items"]]

    incoming = tmp_path / "incoming.jsonl"
    padding = "x" * 3000
    incoming.write_text(
        "".join(
            json.dumps(
                {
                    "id": f"exp_import_{i:04d}",
                    "instruction": f"Imported route {i}. {padding}",
                    "landmarks": ["sofa"],
                }
            )
            + "\n"
            for i in range(400)
        )
    )
    page.evaluate(
        """() => { window.__texts = [];
        new MutationObserver(() => window.__texts.push(document.querySelector('#import-result').textContent))
          .observe(document.querySelector('#import-result'), {childList: true, characterData: true, subtree: true}); }"""
    )
    page.set_input_files("#import-file", str(incoming))
    page.get_by_role("button", name="Upload and import").click()
    result = page.locator("#import-result")
    page.wait_for_function(
        "() => document.querySelector('#import-result').textContent.startsWith('Imported')", timeout=60_000
    )
    assert "400 created, 0 updated, 0 skipped" in result.inner_text()
    assert page.locator("#import-progress").evaluate("p => p.value") == 100
    texts = page.evaluate("() => window.__texts")
    assert any(re.search(r"Uploading incoming\.jsonl: \d+ % \(\d+ of \d+ bytes\)", t) for t in texts), texts
    assert server.sql("SELECT count(*) FROM experiences WHERE id LIKE 'exp_import_%'") == [(400,)]


def test_keys_roles_and_refusals_are_explained(server: Server, robots: Robots, page: Any) -> None:
    urls: list[str] = []
    page.on("request", lambda r: urls.append(r.url))
    page.goto(f"{server.url}/dashboard/")
    alert = page.locator(".signin [role=alert]")
    assert "did not accept the API key" in alert.inner_text()
    page.get_by_label("API key", exact=True).fill("not-a-key")
    page.get_by_role("button", name="Use this key").click()
    page.wait_for_function(
        "() => document.querySelector('.signin [role=alert]')?.textContent.includes('not valid')"
    )
    page.get_by_label("API key", exact=True).fill(KEYS["robot"])
    page.get_by_role("button", name="Use this key").click()
    page.wait_for_function(
        "() => document.querySelector('.signin [role=alert]')?.textContent.includes('robot role')"
    )
    assert "viewer or admin key" in alert.inner_text()

    sign_in(page, server.url, KEYS["viewer"], "#/experiences")
    assert page.locator("#who .role").inner_text() == "Role: viewer · Fleet: default"
    page.get_by_text("Read-only: this key has the viewer role").wait_for()
    page.locator("#experiences-table tbody tr").first.wait_for()
    assert page.get_by_role("button", name="Quarantine").count() == 0
    assert page.get_by_role("button", name="Export JSON Lines").count() == 0

    # the key is revoked while the page streams: the refused handshake is explained from a REST probe
    page.goto(f"{server.url}/dashboard/#/sessions")
    page.get_by_text("Stream: Live").wait_for()
    page.evaluate("() => sessionStorage.setItem('sevln.key', 'revoked-key')")
    _drop_streams(page)
    page.wait_for_function(
        "() => document.querySelector('.stream-state').textContent.includes('did not accept the API key')"
    )
    leaked = [u for u in urls if not u.startswith("ws") and ("secret" in u or "revoked" in u)]
    assert not leaked, leaked


def test_first_load_is_small_keyboard_usable_and_accessible(
    server: Server, robots: Robots, page: Any
) -> None:
    session, job = robots.episode(robots.episodes(8)[2])
    encodings: dict[str, str] = {}
    page.on("response", lambda r: encodings.setdefault(r.url, r.headers.get("content-encoding", "")))
    sign_in(page, server.url, KEYS["admin"])
    page.locator(f'tr[data-session="{session["id"]}"]').wait_for()
    page.wait_for_load_state("networkidle")
    transferred = page.evaluate(
        """() => performance.getEntriesByType('navigation').concat(performance.getEntriesByType('resource'))
             .reduce((n, e) => n + e.transferSize, 0)"""
    )
    assert 0 < transferred < 300_000, transferred
    scripts = [
        u for u in encodings if "/dashboard/static/" in u and u.split("?")[0].endswith((".js", ".css"))
    ]
    assert scripts and all(encodings[u] == "gzip" for u in scripts), encodings

    # keyboard: skip link, then the sections, in order, with a visible focus ring
    page.reload()
    page.locator("#who .role").wait_for()
    seen = []
    for _ in range(5):
        page.keyboard.press("Tab")
        seen.append(page.evaluate("() => document.activeElement.textContent.trim()"))
        outline = page.evaluate("() => getComputedStyle(document.activeElement).outlineStyle")
        assert outline != "none", (seen[-1], outline)
    assert seen == ["Skip to content", "Sessions", "Overview", "Experiences", "Use another key"], seen
    page.keyboard.press("Shift+Tab")
    page.keyboard.press("Enter")  # "Experiences" by keyboard
    page.wait_for_url(re.compile("#/experiences$"))

    views = {
        "sessions": "#/sessions",
        "session": f"#/sessions/{session['id']}",
        "experiences": "#/experiences",
        "experience": f"#/experiences/{job['result']['experience_ids'][0]}",
        "overview": "#/overview",
    }
    ready = {
        "sessions": "#sessions-table tbody tr",
        "session": "#reflection .written",
        "experiences": "#experiences-table tbody tr",
        "experience": "#history tbody tr",
        "overview": "#evolution-chart canvas",
    }
    problems = {}
    for name, hash_ in views.items():
        page.goto(f"{server.url}/dashboard/{hash_}")
        page.locator(ready[name]).first.wait_for()
        page.wait_for_timeout(300)
        found = run_axe(page)
        if found:
            problems[name] = found
    page.evaluate("() => sessionStorage.clear()")
    page.goto(f"{server.url}/dashboard/")
    page.locator(".signin form").wait_for()
    if found := run_axe(page):
        problems["sign-in"] = found
    assert not problems, json.dumps(problems, indent=1)


def test_nothing_from_the_api_is_rendered_as_html(server: Server, page: Any) -> None:
    hostile = '<img src=x onerror="window.__pwned=1"><b id="injected">bold</b>'
    with server.client("admin") as api:
        exp = api.post("/v1/experiences", json={"instruction": hostile, "landmarks": ["<i>sofa</i>"]}).json()
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {KEYS['robot']}"}) as robot:
        sid = robot.post(
            "/v1/sessions", json={"instruction": hostile, "metadata": {"robot": hostile}}
        ).json()["id"]
    sign_in(page, server.url, KEYS["admin"])
    page.locator(f'tr[data-session="{sid}"]').wait_for()
    page.goto(f"{server.url}/dashboard/#/sessions/{sid}")
    page.get_by_text(hostile).first.wait_for()
    page.goto(f"{server.url}/dashboard/#/experiences/{exp['id']}")
    page.locator(".instruction").wait_for()
    assert page.locator(".instruction").inner_text() == hostile
    assert page.locator("#injected").count() == 0
    assert page.evaluate("() => window.__pwned") is None


def test_open_mode_shows_a_banner_and_a_keyed_server_none(
    server: Server, page: Any, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """Without keys everyone who reaches the server is admin and operator: the page says so on every view."""
    sign_in(page, server.url, KEYS["viewer"])
    assert page.locator("#banner").inner_text() == ""
    var = tmp_path_factory.mktemp("dashboard-open-var")
    with Server(open_mode=True, var_dir=var, log_path=Path(var) / "server.log") as open_server:
        sign_in(page, open_server.url, None)
        banner = page.locator("#banner [role=alert]")
        expect(banner).to_contain_text("Open mode")
        expect(banner).to_contain_text("everyone who reaches it is admin and operator")
        page.goto(f"{open_server.url}/dashboard/#/experiences")
        expect(banner).to_be_visible()
        assert "every caller is admin" in (Path(var) / "server.log").read_text()
