"""Abuse: can one fleet's robot key slow another fleet down? Fleet A's robots step over real HTTP against the
embedded default (`sevln serve` as a subprocess, with keys) while fleet B does the worst the limits allow:

  finish     B's admin registers a graph at the caps (5,000 nodes / 50,000 edges) and B's robot finishes
             sessions on it with a 64-place reference path, back to back (the heaviest scoring allowed);
  keyless    29 MB step bodies with a bad key, back to back (each refused from its headers);
  guesses    WebSocket handshakes with bad tokens (100 by default), then HTTP guesses while locked out;
  metadata   sessions with 16 kB of metadata each until B's session quota (set by the operator) refuses them,
             and B's list pages of them.

Phases, A's robots stepping throughout: `before` (no abuse), `abuse` (all of B's loops at once), `after`. A step
or a create counts in the phase during which it was sent. The run fails when A's step p99 or create p99 during
the abuse is over 1.5 times its value before, or any of A's requests failed. It also times, in this process, one
scoring at the caps (what a finish runs under the fleet's bound, off the event loop).
"""

from __future__ import annotations

import asyncio
import os
import random
import secrets
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import websockets

from app.core.metrics import OutcomeEvaluator
from app.core.navgraph import NavigationGraph
from app.services.environments.schemas import MAX_EDGES, MAX_NODES
from app.services.sessions.schemas import MAX_METADATA_BYTES
from app.services.tasks.schemas import MAX_REFERENCE_PATH
from app.sim.synthetic import SyntheticWorld
from bench.distribution import distribution
from bench.http_robot import expect, http_client
from bench.import_load import SteppingRobots
from bench.server import EmbeddedServer

TOLERANCE = 1.5  # A's p99 during the abuse may be at most this many times its p99 before
PHASES = ("before", "abuse", "after")
KEYLESS_BYTES = 29_000_000
ABUSER_SESSION_QUOTA = 100  # B reaches it within the abuse phase


@dataclass(frozen=True)
class AbuseOptions:
    robots: int = 8
    before_s: float = 45.0
    abuse_s: float = 45.0
    after_s: float = 20.0
    ws_guesses: int = 100
    loops: tuple[str, ...] = ("finish", "keyless", "guesses", "metadata")  # which of fleet B's loops run
    seed: int = 0


@dataclass
class Keys:
    """A fresh key set: fleet A's robot, fleet B's robot and admin, and an operator (sets B's quota)."""

    a_robot: str = field(default_factory=lambda: secrets.token_hex(16))
    b_robot: str = field(default_factory=lambda: secrets.token_hex(16))
    b_admin: str = field(default_factory=lambda: secrets.token_hex(16))
    operator: str = field(default_factory=lambda: secrets.token_hex(16))

    def setting(self) -> str:
        return (
            f"{self.a_robot}:robot@fleet-a,{self.b_robot}:robot@fleet-b,{self.b_admin}:admin@fleet-b,"
            f"{self.operator}:operator"
        )


class _Server(EmbeddedServer):
    """The embedded server with the key set and the default guessing limit (60 a minute per address)."""

    def __init__(self, keys: Keys, log_path: Path | None) -> None:
        super().__init__(log_path=log_path, worker_poll_s=0.5)
        self.keys = keys

    def environment(self, var_dir: Path) -> dict[str, str]:
        env = super().environment(var_dir)
        env["SEVLN_API_KEYS"] = self.keys.setting()
        return env


def heavy_graph(seed: int) -> tuple[list[dict[str, Any]], list[list[str]]]:
    """A connected graph at the caps: MAX_NODES places on a jittered line, each joined to the next ten."""
    rng = random.Random(seed)
    nodes = [
        {"id": f"p{i:05d}", "position": [i * 1.5 + rng.random(), rng.random() * 4, 0.0]}
        for i in range(MAX_NODES)
    ]
    reach = MAX_EDGES // MAX_NODES
    edges = [
        [f"p{i:05d}", f"p{j:05d}"]
        for i in range(MAX_NODES)
        for j in range(i + 1, i + 1 + reach)
        if j < MAX_NODES
    ]
    edges += [[f"p{i:05d}", f"p{(i + 37) % MAX_NODES:05d}"] for i in range(MAX_EDGES - len(edges))]
    return nodes, edges[:MAX_EDGES]


def heavy_path() -> list[str]:
    """MAX_REFERENCE_PATH distinct places spread over the graph: one search each at scoring."""
    step = MAX_NODES // MAX_REFERENCE_PATH
    return [f"p{i * step:05d}" for i in range(MAX_REFERENCE_PATH)]


def score_at_caps_ms(seed: int) -> float:
    """In this process: build the graph at the caps and score a 30-place walk against the 64-place path."""
    nodes, edges = heavy_graph(seed)
    started = time.perf_counter()
    graph = NavigationGraph.from_wire(nodes, edges)
    walk = [f"p{i:05d}" for i in range(0, 300, 10)]
    OutcomeEvaluator(graph).evaluate(walk, heavy_path())
    return (time.perf_counter() - started) * 1000.0


def _observation(here: int) -> dict[str, Any]:
    vp = f"p{here:05d}"
    return {
        "viewpoint_id": vp,
        "description": "a long corridor",
        "candidates": [{"viewpoint_id": f"p{here + 1:05d}", "heading": 0.0, "text": "further along"}],
    }


class _FleetB:
    """Fleet B's abuse loops; what each got back."""

    def __init__(self, url: str, keys: Keys, opts: AbuseOptions) -> None:
        self.url, self.keys, self.opts = url, keys, opts
        self.stopping = False
        self.counts: dict[str, dict[str, int]] = {}
        self.finish_ms: list[float] = []
        self.list_ms: list[float] = []

    def _count(self, loop: str, outcome: str) -> None:
        self.counts.setdefault(loop, {}).setdefault(outcome, 0)
        self.counts[loop][outcome] += 1

    async def prepare(self) -> None:
        """The graph at the caps, registered by B's admin (timed as B's PUT), and B's session quota."""
        nodes, edges = heavy_graph(self.opts.seed)
        async with httpx.AsyncClient(base_url=self.url, timeout=300) as client:
            put = await client.put(
                "/v1/environments/corridor",
                json={"nodes": nodes, "edges": edges},
                headers=_auth(self.keys.b_admin),
            )
            expect(put, 200, 201)
            quota = await client.patch(
                "/v1/fleets/fleet-b",
                json={"quotas": {"sessions": ABUSER_SESSION_QUOTA}},
                headers=_auth(self.keys.operator),
            )
            expect(quota, 200)

    async def heavy_finishes(self) -> None:
        path = heavy_path()
        async with httpx.AsyncClient(
            base_url=self.url, timeout=300, headers=_auth(self.keys.b_robot)
        ) as client:
            while not self.stopping:
                made = await client.post(
                    "/v1/sessions",
                    json={"instruction": "walk down the corridor", "environment_id": "corridor"},
                )
                if made.status_code != 201:
                    self._count("finish", str(made.status_code))
                    await asyncio.sleep(0.5)
                    continue
                sid = made.json()["id"]
                await client.post(
                    f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": _observation(0)}
                )
                started = time.perf_counter()
                done = await client.post(f"/v1/sessions/{sid}/finish", json={"reference_path": path})
                self.finish_ms.append((time.perf_counter() - started) * 1000.0)
                self._count("finish", str(done.status_code))

    async def keyless_bodies(self) -> None:
        body = b'{"step_index": 0, "observation": {"viewpoint_id": "' + b"x" * KEYLESS_BYTES + b'"}}'
        bad = {"Authorization": f"Bearer {secrets.token_hex(16)}", "content-type": "application/json"}
        while not self.stopping:
            async with httpx.AsyncClient(base_url=self.url, timeout=60) as client:
                try:
                    resp = await client.post("/v1/sessions/ses_none/steps", content=body, headers=bad)
                    self._count("keyless", str(resp.status_code))
                except httpx.TransportError:
                    self._count("keyless", "closed under the upload")
            await asyncio.sleep(0)

    async def guesses(self) -> None:
        ws = self.url.replace("http://", "ws://") + "/v1/events?token="
        for _ in range(self.opts.ws_guesses):
            if self.stopping:
                return
            try:
                async with websockets.connect(ws + secrets.token_hex(16)) as sock:
                    await asyncio.wait_for(sock.recv(), timeout=10)
            except websockets.InvalidStatus as exc:
                self._count("ws_guess", f"HTTP {exc.response.status_code}")
            except websockets.ConnectionClosed as exc:
                self._count("ws_guess", f"close {exc.rcvd.code if exc.rcvd else 'none'}")
        async with httpx.AsyncClient(base_url=self.url, timeout=30) as client:
            resp = await client.get("/v1/sessions", headers=_auth(secrets.token_hex(16)))
            self._count("http_guess_after", str(resp.status_code))

    async def metadata_and_quota(self) -> None:
        meta = {"blob": "m" * (MAX_METADATA_BYTES - 20)}
        async with httpx.AsyncClient(
            base_url=self.url, timeout=60, headers=_auth(self.keys.b_robot)
        ) as client:
            while not self.stopping:
                made = await client.post(
                    "/v1/sessions", json={"instruction": "fill the store", "metadata": meta}
                )
                self._count("metadata", str(made.status_code))
                started = time.perf_counter()
                page = await client.get("/v1/sessions", params={"limit": 50})
                self.list_ms.append((time.perf_counter() - started) * 1000.0)
                self._count("list", str(page.status_code))
                if made.status_code == 409:
                    await asyncio.sleep(0.2)

    def start(self) -> list[asyncio.Task[None]]:
        loops = {
            "finish": self.heavy_finishes,
            "keyless": self.keyless_bodies,
            "guesses": self.guesses,
            "metadata": self.metadata_and_quota,
        }
        return [asyncio.create_task(loops[name]()) for name in self.opts.loops]


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


async def run_abuse(opts: AbuseOptions, *, out: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the phases; return A's latency per phase, what B's loops got, and the checks."""
    keys = Keys()
    scoring_ms = [score_at_caps_ms(opts.seed) for _ in range(3)]
    world = SyntheticWorld(seed=opts.seed, houses=4)
    marks: dict[str, float] = {}
    load_before = os.getloadavg()
    with _Server(keys, out / "server.log") as server:
        abuser = _FleetB(server.url, keys, opts)
        async with http_client(server.url, api_key=keys.a_robot, concurrency=opts.robots) as client:
            fleet_a = SteppingRobots(client, world, opts.robots)
            robots = fleet_a.start()
            await abuser.prepare()
            await asyncio.sleep(10.0)  # warm-up, not counted
            marks["before"] = time.perf_counter()
            log(f"[abuse] fleet A alone for {opts.before_s:g} s ...")
            await asyncio.sleep(opts.before_s)
            marks["abuse"] = time.perf_counter()
            log(f"[abuse] fleet B at the caps for {opts.abuse_s:g} s ...")
            loops = abuser.start()
            await asyncio.sleep(opts.abuse_s)
            abuser.stopping = True
            marks["after"] = time.perf_counter()
            await asyncio.gather(*loops, return_exceptions=True)
            log(f"[abuse] fleet A alone again for {opts.after_s:g} s ...")
            await asyncio.sleep(opts.after_s)
            marks["end"] = time.perf_counter()
            fleet_a.stopping = True
            await asyncio.gather(*robots)
    bounds = {"before": ("before", "abuse"), "abuse": ("abuse", "after"), "after": ("after", "end")}
    latency = {
        kind: {
            name: distribution(fleet_a.between(marks[a], marks[b], kind)) for name, (a, b) in bounds.items()
        }
        for kind in ("step", "create")
    }
    failures = []
    for kind in ("step", "create"):
        before, during = latency[kind]["before"]["p99"], latency[kind]["abuse"]["p99"]
        if during > TOLERANCE * before:
            failures.append(
                f"fleet A's {kind} p99 rose from {before:.1f} to {during:.1f} ms (> {TOLERANCE}x)"
            )
    if fleet_a.failed:
        failures.append(f"{fleet_a.failed} of fleet A's requests got a 5xx or no answer")
    return {
        "options": asdict(opts),
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "scoring_at_caps_ms": [round(x, 1) for x in scoring_ms],
        "fleet_a_ms": latency,
        "fleet_b": abuser.counts,
        "fleet_b_finish_ms": distribution(abuser.finish_ms),
        "fleet_b_list_ms": distribution(abuser.list_ms),
        "robot_errors": fleet_a.errors[:20],
        "failures": failures,
        "ok": not failures,
    }


def abuse_markdown(result: dict[str, Any], command: str) -> str:
    """The figures as the Markdown of docs/benchmarks.md's "One fleet at the caps"."""
    o = result["options"]
    rows = []
    for kind in ("step", "create"):
        for name in PHASES:
            d = result["fleet_a_ms"][kind][name]
            rows.append(f"| {kind} | {name} | {d['n']} | {d['p50']:.1f} | {d['p99']:.1f} | {d['max']:.1f} |")
    fin = result["fleet_b_finish_ms"]
    return "\n".join(
        [
            f"`{command}` — fleet A: {o['robots']} robots (built-in policy) stepping over HTTP against the embedded "
            f"default with keys; fleet B at the caps ({', '.join(o['loops'])}) for {o['abuse_s']:g} s; "
            f"{result['cpu_count']} CPUs, load "
            f"average {result['loadavg_before'][0]:.2f} before, {result['loadavg_after'][0]:.2f} after.",
            "",
            "| fleet A | phase | requests | p50 ms | p99 ms | max ms |",
            "|---|---|---:|---:|---:|---:|",
            *rows,
            "",
            f"Fleet B got: {result['fleet_b']}. B's finishes at the caps: {fin['n']}, p50 {fin['p50']:.0f} ms, "
            f"max {fin['max']:.0f} ms; one scoring at the caps in-process: "
            f"{', '.join(f'{x:.0f}' for x in result['scoring_at_caps_ms'])} ms.",
            "",
            "ok" if result["ok"] else "FAILED: " + "; ".join(result["failures"]),
            "",
        ]
    )
