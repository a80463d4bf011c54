"""Load benchmark of the scaled deployment: N concurrent robot sessions across the API processes for a while,
then a check of what the database holds against what the robots were told.

Robot i talks to API i % len(apis) only (one httpx.AsyncClient per API) and loops over the dataset's episodes
until the duration is over: PUT the environment (once per scan and API), POST /v1/sessions, POST steps until
`done`, POST finish with the reference path (reflection is on by default). A step POST that fails with a
transport error or 502/503/504 is re-sent with the same step_index (the contract replays the stored decision);
such retries are counted. Once the duration is over no new episode starts, running ones finish, and the
benchmark waits until every finished session's reflection job is done or failed.

Then, straight from PostgreSQL: every session a robot created has exactly `step_count` step rows with indices
0..n-1, the same indices and actions the robot received (nothing lost, nothing duplicated); every finished
session has exactly one reflection job and it is done; every session's event seq is 1..k without gaps. Every
request's status and latency is recorded; a 5xx anywhere fails the run.

With `fleets` > 1 (the default is 2) robot i belongs to fleet `load-{(i // APIs) % fleets}` and calls with that fleet's
robot key (`bootstrap_keys` is the SEVLN_API_KEYS the servers need); the checks then also find nothing that
crossed: every session, its events, its job and the experience reflected from it are in the robot's fleet, and
every experience a session retrieved belongs to its fleet.

Every robot plays through bench.http_robot.HttpRobot (one per API, sharing the encoded observations).
`sevln bench load` is the command line; `run_load` the coroutine (tests/scaled/test_load.py calls it).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import platform
import random
import sys
import time
import uuid
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

from app.sim.world import Episode
from app.sim.worlds import open_world
from bench.distribution import distribution
from bench.http_robot import (
    CONTRACT_MAX_STEPS,
    Exchange,
    HttpRobot,
    ObservationEncoder,
    RetryPolicy,
    RobotError,
    Walk,
)

KINDS = ("environment", "create", "step", "finish")
CROSSING = (
    "sessions_in_another_fleet",
    "events_in_another_fleet",
    "jobs_in_another_fleet",
    "experiences_in_another_fleet",
    "retrieved_from_another_fleet",
)


@dataclass(frozen=True)
class LoadConfig:
    robots: int = 50
    duration_s: float = 120.0
    dataset: str = "synthetic:test"
    data_dir: Path | None = None
    seed: int = 0
    # How long, after the last episode, to wait for the reflection jobs of the finished sessions.
    reflection_timeout_s: float = 120.0
    request_timeout_s: float = 60.0
    # Re-sends of one step (same step_index) after a transport error or 502/503/504, before giving up.
    step_retries: int = 6
    progress_every_s: float = 10.0
    agent_config: dict[str, Any] = field(default_factory=dict)
    # Robots are split over this many fleets, each with its own robot key (1: no key, an open-mode server).
    fleets: int = 2

    def fleet_keys(self) -> list[tuple[str, str | None]]:
        """(fleet, robot key) of each fleet the robots use."""
        if self.fleets <= 1:
            return [("default", None)]
        # bootstrap keys need at least 32 characters (SEVLN_API_KEYS): fixed ones a benchmark can print and reuse
        return [(f"load-{i}", f"load-robot-{i}-bench-key-of-32-characters") for i in range(self.fleets)]


def bootstrap_keys(cfg: LoadConfig) -> str:
    """The SEVLN_API_KEYS the servers need for `cfg` (empty: open mode, one fleet)."""
    return ",".join(f"{key}:robot@{fleet}" for fleet, key in cfg.fleet_keys() if key)


@dataclass
class Request:
    kind: str
    api: int
    status: int  # 0: transport error (no response)
    ms: float
    at_s: float
    error: str | None = None


@dataclass
class Track:
    """What one robot saw of one session."""

    session_id: str
    api: int
    robot: int
    episode_id: str
    scan: str
    fleet: str
    walk: Walk = field(default_factory=Walk)
    finished: bool = False
    job_id: str | None = None
    error: str | None = None


def latency_summary(values: list[float]) -> dict[str, float | int]:
    """count, p50 / p90 / p99 and max of one endpoint's latencies (bench.distribution)."""
    if not values:
        return {"count": 0}
    d = distribution(values)
    return {"count": d["n"], "p50_ms": d["p50"], "p90_ms": d["p90"], "p99_ms": d["p99"], "max_ms": d["max"]}


class LoadRun:
    """The robots, their records, and the checks afterwards."""

    def __init__(
        self,
        cfg: LoadConfig,
        api_urls: list[str],
        conninfo: str,
        *,
        alive: Callable[[], list[str]] | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if not api_urls:
            raise ValueError("at least one API URL is needed")
        self.cfg = cfg
        self.api_urls = api_urls
        self.conninfo = conninfo
        self.alive = alive
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.world = open_world(cfg.dataset, cfg.data_dir, seed=cfg.seed)
        self.episodes: list[Episode] = self.world.episodes(cfg.dataset)
        if not self.episodes:
            raise ValueError(f"the dataset {cfg.dataset} has no episodes")
        random.Random(cfg.seed).shuffle(self.episodes)
        self.run_id = uuid.uuid4().hex[:8]
        self.requests: list[Request] = []
        self.tracks: list[Track] = []
        self.robots: list[list[HttpRobot]] = []  # per API, per fleet
        self.robot_errors: list[str] = []
        self.t0 = 0.0
        self.stop_at = 0.0
        self._observations = ObservationEncoder(self.world)
        self.in_flight = 0

    @property
    def retries(self) -> int:
        """Requests re-sent after a transport error or 502/503/504, over every API."""
        return sum(robot.resends for per_api in self.robots for robot in per_api)

    def _robot_for(self, api: int, client: httpx.AsyncClient) -> HttpRobot:
        """The HTTP robot of one API: re-sends up to step_retries times (0.1 s doubling, at most 2 s), and
        records every request."""

        def record(exchange: Exchange) -> None:
            self.requests.append(
                Request(
                    exchange.kind,
                    api,
                    exchange.status,
                    exchange.ms,
                    exchange.started - self.t0,
                    exchange.error,
                )
            )

        retry = RetryPolicy(resends=self.cfg.step_retries, first_delay_s=0.1, max_delay_s=2.0)
        return HttpRobot(client, self.world, retry=retry, observations=self._observations, on_exchange=record)

    # -- one episode --------------------------------------------------------------------------------------
    async def _episode(self, robot: HttpRobot, api: int, index: int, n: int, episode: Episode) -> None:
        await robot.ensure_environment(episode.scan)
        body = {
            "instruction": episode.instruction,
            "environment_id": episode.scan,
            "external_id": f"load:{self.run_id}:{index}:{n}",
            "metadata": {"load_run": self.run_id, "robot": index, "episode_id": episode.id},
            "config": dict(self.cfg.agent_config),
        }
        session = await robot.create_session(body)
        fleet = self.cfg.fleet_keys()[self._fleet_of(index)][0]
        track = Track(str(session["id"]), api, index, episode.id, episode.scan, fleet)
        self.tracks.append(track)
        try:
            await robot.drive(track.session_id, episode, max_steps=CONTRACT_MAX_STEPS, walk=track.walk)
            finished = await robot.finish(track.session_id, {"reference_path": list(episode.path)})
        except RobotError as exc:
            track.error = str(exc)
            raise
        track.finished = (
            True  # None: a re-sent finish met 409, the first attempt finished it (job looked up in SQL)
        )
        job = (finished or {}).get("reflection_job")
        track.job_id = str(job["id"]) if job else None

    def _fleet_of(self, index: int) -> int:
        """Robot i's fleet: robots alternate over the APIs first, so every fleet uses every API."""
        return (index // len(self.api_urls)) % len(self.cfg.fleet_keys())

    async def _robot(self, index: int) -> None:
        api = index % len(self.api_urls)
        robot = self.robots[api][self._fleet_of(index)]
        n = 0
        while time.perf_counter() < self.stop_at:
            episode = self.episodes[(index + n * self.cfg.robots) % len(self.episodes)]
            self.in_flight += 1
            try:
                await self._episode(robot, api, index, n, episode)
            except RobotError as exc:
                self.robot_errors.append(f"robot {index} (API {api + 1}): {exc}")
                await asyncio.sleep(0.5)
            except Exception as exc:  # noqa: BLE001 - one robot's surprise is a failure, not a crash
                self.robot_errors.append(f"robot {index} (API {api + 1}): {type(exc).__name__}: {exc}")
                await asyncio.sleep(0.5)
            finally:
                self.in_flight -= 1
            n += 1

    def _progress_line(self) -> str:
        codes = Counter(r.status for r in self.requests)
        steps = sum(len(t.walk.steps) for t in self.tracks)
        finished = sum(t.finished for t in self.tracks)
        s5 = sum(v for k, v in codes.items() if k >= 500)
        s4 = sum(v for k, v in codes.items() if 400 <= k < 500)
        return (
            f"[load] {time.perf_counter() - self.t0:6.1f} s  sessions {len(self.tracks)} ({finished} finished, "
            f"{self.in_flight} running)  steps {steps}  5xx {s5}  4xx {s4}  transport errors {codes.get(0, 0)}  "
            f"retries {self.retries}  robot errors {len(self.robot_errors)}"
        )

    async def _progress(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.progress_every_s)
            self.log(self._progress_line())

    # -- after the run ------------------------------------------------------------------------------------
    async def _wait_reflections(self) -> float:
        """Wait until every finished session's reflection jobs are done or failed; returns the seconds waited."""
        import psycopg

        finished = [t.session_id for t in self.tracks if t.finished]
        started = time.monotonic()
        next_log = started + 10.0
        if not finished:
            return 0.0
        async with await psycopg.AsyncConnection.connect(self.conninfo, autocommit=True) as conn:
            while True:
                cur = await conn.execute(
                    "SELECT s.id FROM unnest(%s::text[]) AS s(id) WHERE NOT EXISTS (SELECT 1 FROM jobs j "
                    "WHERE j.session_id = s.id AND j.kind = 'reflection' AND j.status IN ('done', 'failed')) "
                    "OR EXISTS (SELECT 1 FROM jobs j WHERE j.session_id = s.id AND j.kind = 'reflection' "
                    "AND j.status NOT IN ('done', 'failed'))",
                    (finished,),
                )
                pending = len(await cur.fetchall())
                waited = time.monotonic() - started
                if pending == 0:
                    return waited
                if waited > self.cfg.reflection_timeout_s:
                    self.log(f"[load] {pending} reflection jobs still pending after {waited:.0f} s")
                    return waited
                if time.monotonic() >= next_log:
                    next_log += 10.0
                    self.log(f"[load] waiting for {pending} reflection jobs ({waited:.0f} s)")
                await asyncio.sleep(0.5)

    async def verify(self) -> dict[str, Any]:
        """Compare the database with what the robots were told."""
        import psycopg

        ids = [t.session_id for t in self.tracks]
        async with await psycopg.AsyncConnection.connect(self.conninfo) as conn:
            sessions = {
                str(r[0]): (str(r[1]), int(r[2]), int(r[3]))
                for r in await (
                    await conn.execute(
                        "SELECT id, status, step_count, last_seq FROM sessions WHERE id = ANY(%s)", (ids,)
                    )
                ).fetchall()
            }
            crossed = await self._crossed(conn, ids)
            steps: dict[str, list[tuple[int, Any]]] = defaultdict(list)
            for sid, index, action in await (
                await conn.execute(
                    "SELECT session_id, step_index, response->'action' FROM steps WHERE session_id = ANY(%s)",
                    (ids,),
                )
            ).fetchall():
                steps[str(sid)].append((int(index), action))
            jobs: dict[str, list[tuple[str, str, int, str | None]]] = defaultdict(list)
            for sid, job_id, status, attempts, error in await (
                await conn.execute(
                    "SELECT session_id, id, status, attempts, error FROM jobs "
                    "WHERE kind = 'reflection' AND session_id = ANY(%s)",
                    (ids,),
                )
            ).fetchall():
                jobs[str(sid)].append((str(job_id), str(status), int(attempts), error))
            events: dict[str, list[tuple[int, str]]] = defaultdict(list)
            for sid, seq, type_ in await (
                await conn.execute(
                    "SELECT session_id, seq, type FROM events WHERE session_id = ANY(%s) ORDER BY session_id, seq",
                    (ids,),
                )
            ).fetchall():
                events[str(sid)].append((int(seq), str(type_)))
            experiences = {
                str(r[0]): int(r[1])
                for r in await (
                    await conn.execute(
                        "SELECT source_session_id, count(*) FROM experiences "
                        "WHERE source_session_id = ANY(%s) GROUP BY source_session_id",
                        (ids,),
                    )
                ).fetchall()
            }
            orphans = int(
                (
                    await (
                        await conn.execute(
                            "SELECT count(*) FROM sessions WHERE metadata->>'load_run' = %s AND NOT (id = ANY(%s))",
                            (self.run_id, ids),
                        )
                    ).fetchone()
                    or (0,)
                )[0]
            )

        failures: list[str] = []
        lost = duplicated = extra = mismatched = gaps = count_mismatch = 0
        unreflected = duplicate_jobs = event_gaps = event_dups = missing = job_attempts_over_1 = 0
        no_experience = 0
        for t in self.tracks:
            sid = t.session_id
            if sid not in sessions:
                missing += 1
                failures.append(f"{sid}: the session is not in the database")
                continue
            status, step_count, last_seq = sessions[sid]
            rows = steps.get(sid, [])
            stored = {i: a for i, a in rows}
            dup = len(rows) - len(stored)
            decisions = t.walk.decisions
            got = set(decisions)
            lost_here = len(got - set(stored))
            extra_here = len(set(stored) - got)
            bad = sum(1 for i in got & set(stored) if stored[i] != decisions[i])
            duplicated += dup
            lost += lost_here
            extra += extra_here
            mismatched += bad
            if dup or lost_here or extra_here or bad:
                failures.append(
                    f"{sid}: robot got steps {sorted(got)}, the database holds {sorted(i for i, _ in rows)}"
                    + (f" ({bad} with a different action)" if bad else "")
                )
            if set(stored) != set(range(len(stored))):
                gaps += 1
                failures.append(f"{sid}: step indices {sorted(stored)} are not 0..n-1")
            if step_count != len(rows):
                count_mismatch += 1
                failures.append(f"{sid}: step_count {step_count} but {len(rows)} step rows")
            seqs = [s for s, _ in events.get(sid, [])]
            if seqs != list(range(1, len(seqs) + 1)) or last_seq != len(seqs):
                event_gaps += 1
                failures.append(f"{sid}: event seqs {seqs[:10]}... (last_seq {last_seq}) are not 1..k")
            decided = sum(1 for _, ty in events.get(sid, []) if ty == "step.decided")
            if decided != len(rows):
                event_dups += 1
                failures.append(f"{sid}: {decided} step.decided events for {len(rows)} steps")
            if t.finished:
                if status != "finished":
                    failures.append(f"{sid}: finished by the robot but '{status}' in the database")
                js = jobs.get(sid, [])
                if len(js) > 1:
                    duplicate_jobs += 1
                    failures.append(f"{sid}: {len(js)} reflection jobs")
                if not any(j[1] == "done" for j in js):
                    unreflected += 1
                    failures.append(f"{sid}: reflection job(s) {[(j[0], j[1], j[3]) for j in js] or 'none'}")
                elif experiences.get(sid, 0) == 0:
                    no_experience += 1
                job_attempts_over_1 += sum(1 for j in js if j[2] > 1)
        failures += crossed["failures"]
        return {
            "sessions_checked": len(self.tracks),
            "fleets": len(self.cfg.fleet_keys()),
            **{k: v for k, v in crossed.items() if k != "failures"},
            "sessions_missing": missing,
            "orphan_sessions": orphans,
            "lost_steps": lost,
            "duplicated_steps": duplicated,
            "extra_steps": extra,
            "mismatched_decisions": mismatched,
            "sessions_with_step_gaps": gaps,
            "step_count_mismatches": count_mismatch,
            "unreflected_sessions": unreflected,
            "sessions_with_duplicate_jobs": duplicate_jobs,
            "reflections_without_experience": no_experience,
            "jobs_with_retries": job_attempts_over_1,
            "sessions_with_event_gaps": event_gaps,
            "sessions_with_event_count_mismatch": event_dups,
            "failures": failures,
        }

    async def _crossed(self, conn: Any, ids: list[str]) -> dict[str, Any]:
        """What crossed from one fleet to another: sessions, events, jobs and reflected experiences not in the
        robot's fleet, and retrieved experiences of another fleet."""
        fleet_of = {t.session_id: t.fleet for t in self.tracks}
        out: dict[str, Any] = {"failures": []}
        queries = {
            "sessions_in_another_fleet": "SELECT id, fleet_id FROM sessions WHERE id = ANY(%s)",
            "events_in_another_fleet": "SELECT session_id, fleet_id FROM events WHERE session_id = ANY(%s)",
            "jobs_in_another_fleet": "SELECT session_id, fleet_id FROM jobs WHERE session_id = ANY(%s)",
            "experiences_in_another_fleet": (
                "SELECT source_session_id, fleet_id FROM experiences WHERE source_session_id = ANY(%s)"
            ),
        }
        for name, sql in queries.items():
            rows = await (await conn.execute(sql, (ids,))).fetchall()
            wrong = [(str(sid), str(f)) for sid, f in rows if fleet_of.get(str(sid)) != str(f)]
            out[name] = len(wrong)
            out["failures"] += [
                f"{sid}: a row of {name.split('_in_')[0]} is in fleet {f}" for sid, f in wrong[:20]
            ]
        retrieved = await (
            await conn.execute(
                "SELECT s.id, r->>'id' FROM sessions s, json_array_elements(s.retrieved::json) r "
                "WHERE s.id = ANY(%s)",
                (ids,),
            )
        ).fetchall()
        exp_ids = sorted({str(e) for _, e in retrieved})
        exp_fleets: dict[str, set[str]] = defaultdict(set)
        for eid, f in await (
            await conn.execute("SELECT id, fleet_id FROM experiences WHERE id = ANY(%s)", (exp_ids,))
        ).fetchall():
            exp_fleets[str(eid)].add(str(f))
        wrong_hits = [
            (str(s), str(e)) for s, e in retrieved if fleet_of.get(str(s)) not in exp_fleets[str(e)]
        ]
        out["retrieved_from_another_fleet"] = len(wrong_hits)
        out["experiences_retrieved"] = len(retrieved)
        out["failures"] += [f"{s} retrieved {e}, not an experience of its fleet" for s, e in wrong_hits[:20]]
        return out

    # -- the whole run ------------------------------------------------------------------------------------
    async def run(self) -> dict[str, Any]:
        cfg = self.cfg
        load_start = os.getloadavg()
        limits = httpx.Limits(max_connections=cfg.robots + 8, max_keepalive_connections=cfg.robots + 8)
        clients = [
            [
                httpx.AsyncClient(
                    base_url=url,
                    timeout=cfg.request_timeout_s,
                    limits=limits,
                    headers={"Authorization": f"Bearer {key}"} if key else None,
                )
                for _, key in cfg.fleet_keys()
            ]
            for url in self.api_urls
        ]
        self.robots = [[self._robot_for(api, c) for c in per_api] for api, per_api in enumerate(clients)]
        self.t0 = time.perf_counter()
        self.stop_at = self.t0 + cfg.duration_s
        started_at = time.time()
        progress = asyncio.create_task(self._progress())
        try:
            await asyncio.gather(*(self._robot(i) for i in range(cfg.robots)))
        finally:
            progress.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await progress
            for client in (c for per_api in clients for c in per_api):
                await client.aclose()
        load_wall = time.perf_counter() - self.t0
        load_end = os.getloadavg()
        self.log(self._progress_line() + "  (robots done)")
        waited = await self._wait_reflections()
        checks = await self.verify()
        dead = self.alive() if self.alive is not None else []
        return self._report(started_at, load_wall, waited, load_start, load_end, checks, dead)

    def _report(
        self,
        started_at: float,
        load_wall: float,
        waited: float,
        load_start: tuple[float, float, float],
        load_end: tuple[float, float, float],
        checks: dict[str, Any],
        dead: list[str],
    ) -> dict[str, Any]:
        cfg = self.cfg
        codes = Counter(r.status for r in self.requests)
        server_errors = sum(v for k, v in codes.items() if k >= 500)
        client_errors = sum(v for k, v in codes.items() if 400 <= k < 500)
        steps = sum(len(t.walk.steps) for t in self.tracks)
        finished = sum(t.finished for t in self.tracks)
        per_kind: dict[str, Any] = {}
        for kind in KINDS:
            rs = [r for r in self.requests if r.kind == kind]
            summary: dict[str, Any] = dict(latency_summary([r.ms for r in rs if r.status]))
            summary["statuses"] = {str(k): v for k, v in sorted(Counter(r.status for r in rs).items())}
            per_kind[kind] = summary
        per_api = []
        for i, url in enumerate(self.api_urls):
            rs = [r for r in self.requests if r.api == i]
            per_api.append(
                {
                    "url": url,
                    "requests": len(rs),
                    "steps": sum(len(t.walk.steps) for t in self.tracks if t.api == i),
                    "5xx": sum(1 for r in rs if r.status >= 500),
                }
            )
        errors_5xx = [
            f"{r.kind} {r.status} at {r.at_s:.1f} s: {r.error}" for r in self.requests if r.status >= 500
        ]
        failures: list[str] = []
        if server_errors:
            failures.append(f"{server_errors} responses were 5xx")
        for name in (
            "lost_steps",
            "duplicated_steps",
            "extra_steps",
            "mismatched_decisions",
            "sessions_with_step_gaps",
            "step_count_mismatches",
            "sessions_missing",
            "unreflected_sessions",
            "sessions_with_duplicate_jobs",
            "sessions_with_event_gaps",
            "sessions_with_event_count_mismatch",
            *CROSSING,
        ):
            if checks[name]:
                failures.append(f"{name.replace('_', ' ')}: {checks[name]}")
        if self.robot_errors:
            failures.append(f"{len(self.robot_errors)} episodes were abandoned on an unexpected answer")
        if finished == 0:
            failures.append("no session finished")
        failures += dead
        return {
            "config": {
                **{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
                "apis": self.api_urls,
                "run_id": self.run_id,
                "episodes_in_dataset": len(self.episodes),
            },
            "machine": {
                "cpu_count": os.cpu_count(),
                "load_average_start": [round(x, 2) for x in load_start],
                "load_average_end": [round(x, 2) for x in load_end],
                "platform": platform.platform(),
                "python": platform.python_version(),
            },
            "started_at": started_at,
            "totals": {
                "load_wall_s": round(load_wall, 2),
                "reflection_wait_s": round(waited, 2),
                "requests": len(self.requests),
                "sessions_created": len(self.tracks),
                "sessions_finished": finished,
                "steps": steps,
                "steps_per_s": round(steps / load_wall, 2) if load_wall else 0.0,
                "sessions_per_s": round(finished / load_wall, 3) if load_wall else 0.0,
                "requests_per_s": round(len(self.requests) / load_wall, 2) if load_wall else 0.0,
                "5xx": server_errors,
                "4xx": client_errors,
                "transport_errors": codes.get(0, 0),
                "retries": self.retries,
                "robot_errors": len(self.robot_errors),
            },
            "latency": per_kind,
            "per_api": per_api,
            "checks": {k: v for k, v in checks.items() if k != "failures"},
            "ok": not failures,
            "failures": failures,
            "details": {
                "check_failures": checks["failures"][:200],
                "robot_errors": self.robot_errors[:200],
                "5xx": errors_5xx[:200],
            },
        }


async def run_load(
    cfg: LoadConfig,
    api_urls: list[str],
    conninfo: str,
    *,
    alive: Callable[[], list[str]] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the load against running APIs whose database `conninfo` (psycopg) reaches; returns the report."""
    return await LoadRun(cfg, api_urls, conninfo, alive=alive, log=log).run()


def markdown(report: dict[str, Any], command: str = "") -> str:
    """The report as a short Markdown section (figures table, latency table, failures)."""
    t, c, m, cfg = report["totals"], report["checks"], report["machine"], report["config"]
    lines = [
        f"### Load: {cfg['robots']} robots, {len(cfg['apis'])} APIs, {cfg['duration_s']:g} s "
        f"({'PASS' if report['ok'] else 'FAIL'})",
        "",
    ]
    if command:
        lines += [f"`{command}`", ""]
    lines += [
        f"Machine: {m['cpu_count']} CPUs, load average {m['load_average_start'][0]:.2f} at the start, "
        f"{m['load_average_end'][0]:.2f} at the end; dataset {cfg['dataset']}.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| sessions created / finished | {t['sessions_created']} / {t['sessions_finished']} |",
        f"| steps | {t['steps']} |",
        f"| throughput | {t['steps_per_s']} steps/s, {t['sessions_per_s']} sessions/s, {t['requests_per_s']} req/s |",
        f"| load phase (incl. drain) | {t['load_wall_s']} s |",
        f"| reflection wait after the load | {t['reflection_wait_s']} s |",
        f"| 5xx / 4xx / transport errors | {t['5xx']} / {t['4xx']} / {t['transport_errors']} |",
        f"| step retries (same step_index) | {t['retries']} |",
        f"| fleets / rows or retrievals that crossed between them | {c.get('fleets', 1)} / "
        f"{sum(c.get(k, 0) for k in CROSSING)} (of {c.get('experiences_retrieved', 0)} retrievals) |",
        f"| lost / duplicated / extra / mismatched steps | {c['lost_steps']} / {c['duplicated_steps']} / "
        f"{c['extra_steps']} / {c['mismatched_decisions']} |",
        f"| sessions with step gaps / step_count mismatch | {c['sessions_with_step_gaps']} / "
        f"{c['step_count_mismatches']} |",
        f"| unreflected finished sessions | {c['unreflected_sessions']} |",
        f"| sessions with event seq gaps | {c['sessions_with_event_gaps']} |",
        f"| abandoned episodes | {t['robot_errors']} |",
        "",
        "| endpoint | requests | p50 ms | p90 ms | p99 ms | max ms |",
        "|---|---|---|---|---|---|",
    ]
    for kind, s in report["latency"].items():
        if s.get("count"):
            lines.append(
                f"| {kind} | {s['count']} | {s['p50_ms']} | {s['p90_ms']} | {s['p99_ms']} | {s['max_ms']} |"
            )
    if report["failures"]:
        lines += ["", "Failures:", *(f"- {f}" for f in report["failures"])]
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], out_dir: Path, command: str = "") -> str:
    """Write load.json and load.md under out_dir; returns the Markdown."""
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {**report, "command": command}
    (out_dir / "load.json").write_text(json.dumps(report, indent=2) + "\n")
    text = markdown(report, command)
    (out_dir / "load.md").write_text(text)
    return text
