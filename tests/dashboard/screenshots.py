"""Screenshots of the dashboard for the README (docs/img/dashboard-*.png), from a real server with real
episodes: `.venv/bin/python -m tests.dashboard.screenshots [--out docs/img]`.

It starts the service with keys on a free port, drives synthetic episodes over HTTP (reflection on), quarantines
one experience, and photographs the session view of an episode that reflection corrected, the experience console
and the overview in headless Chromium."""

from __future__ import annotations

import argparse
from pathlib import Path

from tests.dashboard.harness import KEYS, Robots, Server, Stepper, chromium, missing_browser, sign_in

EPISODES = 14


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    args = parser.parse_args()
    why = missing_browser()
    if why:
        raise SystemExit(why)
    args.out.mkdir(parents=True, exist_ok=True)
    with Server() as server:
        robots = Robots(server.url, KEYS["robot"])
        try:
            robots.register_all()
            corrected = None
            for episode in robots.episodes(EPISODES):
                session, job = robots.episode(episode)
                with server.client("viewer") as api:
                    for exp_id in job["result"]["experience_ids"]:
                        if api.get(f"/v1/experiences/{exp_id}").json()["revised"] and corrected is None:
                            corrected = session["id"]
            live = Stepper(robots, robots.episodes(EPISODES + 1)[-1], metadata={"robot": "r2"})
            for _ in range(2):
                live.step()
            with server.client("admin") as api:
                first = api.get("/v1/experiences", params={"limit": 1}).json()["items"][0]
                api.patch(
                    f"/v1/experiences/{first['id']}",
                    json={"status": "quarantined", "version": first["version"]},
                )
            with chromium() as browser:
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                sign_in(page, server.url, KEYS["admin"])
                page.locator("#sessions-table tbody tr").nth(EPISODES).wait_for()
                page.wait_for_timeout(1500)
                page.screenshot(path=str(args.out / "dashboard-sessions.png"))
                target = corrected or live.id
                page.goto(f"{server.url}/dashboard/#/sessions/{target}")
                page.locator("#reflection .written .revised, #reflection .written p").first.wait_for()
                page.wait_for_timeout(1000)
                page.screenshot(path=str(args.out / "dashboard-session.png"), full_page=True)
                page.goto(f"{server.url}/dashboard/#/experiences")
                page.locator("#experiences-table tbody tr").first.wait_for()
                page.wait_for_timeout(500)
                page.screenshot(path=str(args.out / "dashboard-console.png"))
                page.goto(f"{server.url}/dashboard/#/overview")
                page.locator("#evolution-chart canvas").wait_for()
                page.wait_for_timeout(2500)
                page.screenshot(path=str(args.out / "dashboard-overview.png"), full_page=True)
        finally:
            robots.close()
    for name in ("sessions", "session", "console", "overview"):
        print(args.out / f"dashboard-{name}.png")


if __name__ == "__main__":
    main()
