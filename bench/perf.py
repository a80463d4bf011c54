"""Performance figures: steps/s with 1/8/32 robots (built-in policy, and the LLM policy against a fake
OpenAI-compatible server answering after a fixed delay), HTTP vs in-process wall time, retrieval latency with
1k/10k/100k experiences in a real Chroma store, and prompt size at steps 1, 5, 10 and 15."""

from __future__ import annotations

import asyncio
import json
import os
import random
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core.agent import LESSON_SHOTS
from app.core.builtin_policy import BuiltinParams
from app.core.decision import Action, Decision
from app.core.experience import Experience
from app.core.lessons import Lesson
from app.core.policy import DecisionContext, Policy
from app.core.ports import Embedder
from app.settings import default_embedder_workers
from app.sim.world import Episode, NavigationWorld
from app.sim.worlds import open_world
from bench.config import BenchConfig
from bench.distribution import distribution
from bench.harness import load_embedder, open_backend, play, read_experiences, set_torch_threads
from bench.records import EpisodeRecord

PROMPT_STEPS = (1, 5, 10, 15)
Log = Callable[[str], None]


@dataclass
class PerfOptions:
    dataset: str = "synthetic:test"
    data_dir: Path | None = None
    concurrency: list[int] = field(default_factory=lambda: [1, 8, 32])
    episodes_per_robot: int = 2
    retrieval_sizes: list[int] = field(default_factory=lambda: [1000, 10000, 100000])
    retrieval_queries: int = 200
    llm_delay_ms: float = 500.0
    prompt_episodes: int = 10
    prompt_warmup: int = 20
    overhead_episodes: int = 30
    torch_threads: int = 1
    lesson_sizes: list[int] = field(default_factory=lambda: [1000, 10000, 100000])
    lesson_episodes: int = 20
    # A fill's experiences.jsonl to measure the lessons' cost on, instead of synthetic stores.
    lesson_store: Path | None = None
    parts: set[str] = field(
        default_factory=lambda: {"throughput", "llm", "retrieval", "prompt", "overhead", "lessons"}
    )


# Experiences of a measured store written one at a time as reflection jobs write them (the rest is loaded).
REAL_WRITES = 30


def split_lesson_store(path: Path) -> tuple[list[Experience], list[Experience]]:
    """A fill's experiences as (those to load, the last REAL_WRITES to write as reflections); ValueError with a
    sentence where the file is not experiences or holds too few."""
    stored = read_experiences(path)
    if len(stored) <= REAL_WRITES:
        raise ValueError(
            f"{path} holds {len(stored)} experiences; a store to measure needs more than the {REAL_WRITES} "
            "written as reflections"
        )
    return stored[:-REAL_WRITES], stored[-REAL_WRITES:]


def _pool(world: NavigationWorld, dataset: str, n: int) -> list[Episode]:
    """n episodes (the split's first ones, repeated if the split is shorter)."""
    episodes = world.episodes(dataset)
    return [episodes[i % len(episodes)] for i in range(n)]


def _rate(records: Sequence[EpisodeRecord], wall: float) -> dict[str, Any]:
    steps = sum(r.steps for r in records)
    return {
        "episodes": len(records),
        "steps": steps,
        "wall_s": round(wall, 3),
        "steps_per_s": round(steps / max(wall, 1e-9), 3),
        "step_wall_ms": distribution(t.wall_ms for r in records for t in r.step_timings),
        "step_split_mean_ms": {
            part: round(
                statistics.fmean(getattr(t, f"{part}_ms") for r in records for t in r.step_timings), 2
            )
            for part in ("http", "service", "policy", "llm")
        },
        "session_start_ms": distribution(r.start_ms for r in records),
    }


async def _measure(backend: Any, episodes: list[Episode], cfg: BenchConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    records, error = await play(backend, episodes, cfg)
    wall = time.perf_counter() - t0
    if error:
        raise RuntimeError(error)
    return _rate(records, wall)


async def throughput(opts: PerfOptions, world: NavigationWorld, *, llm: bool, log: Log) -> dict[str, Any]:
    """Steps/s over HTTP for each robot count, reflection off (a fixed, empty store).

    Built-in policy: every robot count plays the same max(N)·k episodes on a fresh embedded server (so no run
    profits from embeddings another one cached), after one warm-up episode from the end of the split. LLM
    policy (fake server, fixed delay): one server, N·k episodes per robot count; the policy does no embedding.
    """
    from bench.fake_llm import FakeLLMServer

    counts = sorted(set(opts.concurrency))
    fake = FakeLLMServer(delay_ms=opts.llm_delay_ms, mode="fixed", stop_at=6) if llm else None
    base: dict[str, Any] = {
        "dataset": opts.dataset,
        "data_dir": opts.data_dir,
        "reflection": False,
        "shots": 2,
        # every robot count against the same server configuration (the default's worker processes)
        "embedder_processes": default_embedder_workers(),
    }
    if fake is not None:
        fake.start()
        base.update({"policy": "llm", "llm": {"base_url": fake.base_url, "model": "fake"}})
    split = world.episodes(opts.dataset)
    warmup = [split[-1]]
    rows: dict[str, Any] = {}
    info: dict[str, Any] = {}
    try:
        top = BenchConfig.model_validate({**base, "concurrency": max(counts)})
        if llm:
            async with open_backend(top, world) as (backend, info):
                await play(backend, warmup, BenchConfig.model_validate(base))
                for n in counts:
                    cfg = BenchConfig.model_validate({**base, "concurrency": n})
                    rows[str(n)] = await _measure(
                        backend, _pool(world, opts.dataset, n * opts.episodes_per_robot), cfg
                    )
                    log(f"llm throughput, {n} robots: {rows[str(n)]['steps_per_s']} steps/s")
        else:
            episodes = _pool(world, opts.dataset, max(counts) * opts.episodes_per_robot)
            for n in counts:
                cfg = BenchConfig.model_validate({**base, "concurrency": n})
                async with open_backend(cfg, world) as (backend, info):
                    await play(backend, warmup, BenchConfig.model_validate(base))
                    rows[str(n)] = await _measure(backend, episodes, cfg)
                log(f"builtin throughput, {n} robots: {rows[str(n)]['steps_per_s']} steps/s")
    finally:
        if fake is not None:
            fake.stop()
    one = rows[str(counts[0])]["steps_per_s"]
    for row in rows.values():
        row["speedup_vs_1"] = round(row["steps_per_s"] / one, 2) if one else None
    return {
        "policy": "llm (fake server)" if llm else "builtin",
        "llm_delay_ms": opts.llm_delay_ms if llm else None,
        "server": info,
        "robots": rows,
    }


async def overhead(opts: PerfOptions, world: NavigationWorld, log: Log) -> dict[str, Any]:
    """Wall time of the same episodes with reflection, in-process vs over HTTP (one robot, dataset order).

    Each side loads its own embedder (a cold embedding cache, as a fresh run has).
    """
    out: dict[str, Any] = {}
    episodes = world.episodes(opts.dataset)[: opts.overhead_episodes]
    for mode in ("in-process", "http"):
        cfg = BenchConfig.model_validate(
            {
                "dataset": opts.dataset,
                "data_dir": opts.data_dir,
                "mode": mode,
                "torch_threads": opts.torch_threads,
            }
        )
        async with open_backend(cfg, world) as (backend, _info):
            t0 = time.perf_counter()
            records, error = await play(backend, episodes, cfg)
            wall = time.perf_counter() - t0
        if error:
            raise RuntimeError(error)
        out[mode] = {**_rate(records, wall), "trajectories": [r.trajectory for r in records]}
        log(f"{mode}: {len(records)} episodes with reflection in {wall:.1f} s")
    same = sum(
        a == b
        for a, b in zip(out["in-process"].pop("trajectories"), out["http"].pop("trajectories"), strict=True)
    )
    return {
        "episodes": len(episodes),
        "in_process_s": out["in-process"]["wall_s"],
        "http_s": out["http"]["wall_s"],
        "ratio": round(out["http"]["wall_s"] / max(out["in-process"]["wall_s"], 1e-9), 3),
        "identical_trajectories": same,
        "detail": out,
    }


def synthetic_experience(
    i: int, rng: random.Random, terms: Sequence[str], *, prefix: str = "exp_perf"
) -> Any:
    """A plausible experience (random landmarks, one revised decision) for filling a store in benchmarks."""
    from app.core.experience import Experience

    lms = rng.sample(list(terms), rng.randint(2, 5))
    return Experience.model_validate(
        {
            "id": f"{prefix}_{i:06d}",
            "landmarks": lms,
            "instruction": "Walk past the " + ", then the ".join(lms) + " and stop.",
            "environment_id": f"scan{i % 90:02d}",
            "scenes": [
                {"step_index": s, "viewpoint_id": f"v{s}", "description": f"a room with a {lm}"}
                for s, lm in enumerate(lms)
            ],
            "decisions": [
                {
                    "step_index": 0,
                    "viewpoint_id": "v0",
                    "thinking": "t",
                    "planning": "p",
                    "action": {"type": "move", "viewpoint_id": "v1"},
                    "chosen_text": f"a {lms[0]}",
                }
            ],
            "revised": {
                "step_index": 0,
                "thinking": "the other way",
                "planning": "turn around",
                "action": {"type": "move", "viewpoint_id": "v2"},
                "correct_text": f"a {lms[-1]}",
            },
            "outcome": {"ne": round(rng.uniform(0, 10), 2), "sr": float(rng.random() < 0.5)},
        }
    )


def _synthetic_experience_json(i: int, rng: random.Random, terms: Sequence[str]) -> tuple[str, str]:
    exp = synthetic_experience(i, rng, terms)
    return exp.id, exp.model_dump_json()


def retrieval(opts: PerfOptions, embedder: Embedder, log: Log) -> dict[str, Any]:
    """Latency of one retrieval at each store size in a real Chroma PersistentClient (ChromaExperienceIndex).

    Stored vectors are random unit vectors (embedding 100k texts would take longer than the benchmark itself);
    queries are real: `index` = ChromaExperienceIndex.query(k=2) with a random unit vector (the index holds only
    active experiences, so it queries without a metadata filter), `unfiltered` = the raw collection query,
    `retriever` = ExperienceRetriever.retrieve_sync(k=2), i.e. a fresh (uncached) MiniLM embedding of a
    landmark query plus the index query.
    """
    from app.adapters.chroma_index import ChromaExperienceIndex, make_client
    from app.adapters.record_body import BODY_KEY, pack_body
    from app.core.experience import Experience
    from app.core.landmarks import OBJECTS, ROOMS, STRUCTURES
    from app.core.retrieval import ExperienceRetriever

    terms = sorted({t for t in (*ROOMS, *OBJECTS, *STRUCTURES) if t})
    rng = random.Random(0)
    nprng = np.random.default_rng(0)
    sizes = sorted(set(opts.retrieval_sizes))
    rows: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="sevln-perf-chroma-") as tmp:
        client = make_client(path=Path(tmp))
        index = ChromaExperienceIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)
        retriever = ExperienceRetriever(embedder, index)
        collection = index._collection  # bulk load straight into the same collection the index queries
        batch = min(int(client.get_max_batch_size()), 5000)
        have = 0
        for size in sizes:
            t0 = time.perf_counter()
            while have < size:
                n = min(batch, size - have)
                pairs = [_synthetic_experience_json(have + j, rng, terms) for j in range(n)]
                vecs = nprng.standard_normal((n, embedder.dimension)).astype(np.float32)
                vecs /= np.linalg.norm(vecs, axis=1, keepdims=True)
                collection.add(
                    ids=[p[0] for p in pairs],
                    embeddings=vecs,
                    metadatas=[  # as ChromaExperienceIndex.upsert writes them: the body in the metadata
                        {
                            "status": "active",
                            "version": 1,
                            "environment_id": f"scan{(have + j) % 90:02d}",
                            BODY_KEY: pack_body(pairs[j][1]),
                        }
                        for j in range(n)
                    ],
                )
                have += n
            load_s = time.perf_counter() - t0
            qs = nprng.standard_normal((opts.retrieval_queries, embedder.dimension)).astype(np.float32)
            qs /= np.linalg.norm(qs, axis=1, keepdims=True)
            index.query(qs[0], 2)
            idx_ms = []
            for q in qs:
                t1 = time.perf_counter()
                hits = index.query(q, 2)
                idx_ms.append((time.perf_counter() - t1) * 1000.0)
                assert len(hits) == 2 and isinstance(hits[0][0], Experience)
            raw_ms = []
            for q in qs:
                t1 = time.perf_counter()
                raw = collection.query(
                    query_embeddings=q.reshape(1, -1), n_results=2, include=["metadatas", "distances"]
                )
                raw_ms.append((time.perf_counter() - t1) * 1000.0)
                assert len(raw["ids"][0]) == 2
            full_ms = []
            for j in range(min(100, opts.retrieval_queries)):
                lms = rng.sample(terms, 3) + [f"perf-{size}-{j}"]
                t1 = time.perf_counter()
                retriever.retrieve_sync(lms, "walk past " + " and ".join(lms), 2)
                full_ms.append((time.perf_counter() - t1) * 1000.0)
            rows[str(size)] = {
                "count": index.count(),
                "load_s": round(load_s, 2),
                "index_query_ms": distribution(idx_ms),
                "unfiltered_query_ms": distribution(raw_ms),
                "retriever_ms": distribution(full_ms),
            }
            log(
                f"retrieval at {size}: index p50 {rows[str(size)]['index_query_ms']['p50']} ms, "
                f"with embedding p50 {rows[str(size)]['retriever_ms']['p50']} ms"
            )
    return {
        "store": "Chroma PersistentClient (hnsw, cosine) via app.adapters.chroma_index",
        "k": 2,
        "sizes": rows,
    }


def _synthetic_lesson(i: int, rng: random.Random, terms: Sequence[str]) -> Lesson:
    """A lesson of realistic length (goal ~40 chars, captions ~60) for store-size measurements, in the mix a
    reflection writes (a 1,400-episode r2r:train fill, 38,351 lessons: 45 % option judgments, 30 %
    stop-state judgments, 20 % move and 5 % stop lessons)."""
    a, b, c = rng.sample(list(terms), 3)
    slot = i % 20
    if slot == 19:
        return Lesson(
            kind="stop",
            goal=f"the {a} by the {b}",
            step_index=5,
            place=f"a {a} with a {c} beside it",
            verdict="stop_here" if i % 2 else "go_on",
        )
    if slot < 9:
        return Lesson(
            kind="option",
            goal=f"walk past the {a} toward the {b}",
            step_index=i % 6,
            option_text=f"a doorway to a {b} with a {c}",
            option_direction="left",
            verdict="the_way" if i % 4 == 0 else "not_the_way",
        )
    if slot < 15:
        return Lesson(
            kind="stop_state",
            goal=f"the {a} by the {b}",
            step_index=i % 6,
            state={"moves": float(i % 7), "words": float(8 + i % 30), "final_sim": rng.random()},
            verdict="stop_here" if i % 5 == 0 else "go_on",
            next_verdict="go_on",
        )
    return Lesson(
        kind="move",
        goal=f"walk past the {a} toward the {b}",
        step_index=i % 6,
        moves=i % 6,
        right_text=f"a doorway to a {b} with a {c}",
        right_direction="left",
        wrong_text=f"a hallway with a {a}" if i % 3 else "",
        wrong_direction="right" if i % 3 else "",
    )


def _unit_vectors(lessons: Sequence[Lesson], dimension: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Random index vectors of the width each lesson's kind has (`record_vector`: its key, an option judgment's
    twice as wide, and a move lesson's two look vectors), unit parts; a stop state's key is its scaled state."""
    from app.adapters.lesson_records import key_dimension
    from app.core.lessons import LOOK_PARTS
    from app.core.retrieval import record_vector
    from app.core.stopping import state_key

    def unit(width: int) -> np.ndarray:
        v = rng.standard_normal(width).astype(np.float32)
        return v / np.linalg.norm(v)

    out = []
    for lesson in lessons:
        if lesson.kind == "stop_state":
            out.append(state_key(lesson.state).astype(np.float32))
            continue
        key = unit(key_dimension(lesson.kind, dimension))
        out.append(record_vector(key, [unit(dimension) for _ in range(LOOK_PARTS[lesson.kind])]))
    return out


def _reflection_experience(i: int, rng: random.Random, terms: Sequence[str]) -> Experience:
    """What one reflection job writes: an experience with the 27 lessons an episode gives in that fill (per
    experience 12.3 option and 8.2 stop-state judgments, 5.3 move and 1.5 stop lessons: here 12, 8, 5 and 2)."""
    from app.core.experience import Experience

    slots = [*range(9), 0, 1, 2, *range(9, 15), 9, 10, *range(15, 19), 15, 19, 19]
    lessons = [_synthetic_lesson(20 * n + slot, rng, terms) for n, slot in enumerate(slots)]
    return Experience(
        id=f"exp_write_{i}",
        landmarks=rng.sample(list(terms), 3),
        instruction="walk past it",
        environment_id=f"scan{i % 90:02d}",
        lessons=lessons,
    )


class LessonTimer:
    """Wraps the built-in policy: times each decision with what a store gives a session (its lessons, option
    judgments and stop model) and without any, on the same context (the lesson query is timed apart; a
    session's lessons are cached)."""

    name = "builtin"

    def __init__(self, inner: Policy, retriever: Any) -> None:
        self.inner = inner
        self.retriever = retriever
        self.with_ms: list[float] = []
        self.without_ms: list[float] = []
        self.hits_mean: list[float] = []

    async def decide(self, ctx: DecisionContext) -> Decision:
        from app.core.instruction import split_instruction
        from app.core.policy import LessonContext
        from app.core.retrieval import SessionOptionJudgments, SessionStopStates

        subs = split_instruction(ctx.instruction)
        move = self.retriever.lessons_for([s.text for s in subs], "move", LESSON_SHOTS)
        stop = self.retriever.lessons_for([subs[-1].target_text], "stop", LESSON_SHOTS)[0]
        lessons = LessonContext(
            move=move,
            stop=stop,
            options=SessionOptionJudgments(self.retriever),
            stop_states=SessionStopStates(self.retriever),
        )
        self.hits_mean.append(sum(len(h) for h in move) + len(stop))
        state = dict(ctx.policy_state)
        # Both orders in turn: the second run finds the policy's caption embeddings cached.
        order = [(LessonContext(), self.without_ms), (lessons, self.with_ms)]
        if len(self.with_ms) % 2:
            order.reverse()
        decision: Decision | None = None
        for given, sink in order:
            ctx.policy_state.clear()
            ctx.policy_state.update(state)
            ctx.lessons = given
            t0 = time.perf_counter()
            got = await self.inner.decide(ctx)
            sink.append((time.perf_counter() - t0) * 1000.0)
            if given is lessons:
                decision, kept = got, dict(ctx.policy_state)
        ctx.policy_state.clear()
        ctx.policy_state.update(kept)
        assert decision is not None
        return decision


async def lessons_cost(
    opts: PerfOptions, world: NavigationWorld, embedder: Embedder, log: Log
) -> dict[str, Any]:
    """What lessons cost at 1k/10k/100k lessons in a real Chroma store: the lesson query of one session (its
    sub-instructions at once, k=48, with and without the embedding), a step's option-judgment query (5 options,
    k as the policy asks), a reflection job's Chroma write (an experience and its 27 lessons) and the built-in
    policy's per-step time with those lessons and judgments against none. With `opts.lesson_store` (a fill's
    experiences.jsonl) the store is that one instead, its real lessons embedded as the service would (all but
    its last REAL_WRITES experiences, which are then written one at a time as reflection jobs write them)."""
    from app.adapters.chroma_index import ChromaExperienceIndex, make_client
    from app.adapters.chroma_lessons import ChromaLessonIndex
    from app.core.retrieval import ExperienceRetriever

    rng = random.Random(0)
    nprng = np.random.default_rng(0)
    rows: dict[str, Any] = {}
    episodes = world.episodes(opts.dataset)[: opts.lesson_episodes]
    with tempfile.TemporaryDirectory(prefix="sevln-perf-lessons-") as tmp:
        client = make_client(path=Path(tmp))
        experiences = ChromaExperienceIndex(
            client, model_name=embedder.model_name, dimension=embedder.dimension
        )
        lessons = ChromaLessonIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)
        retriever = ExperienceRetriever(embedder, experiences, lessons=lessons)
        costs = _LessonCosts(opts, world, retriever, (experiences, lessons), episodes, log)
        terms = costs.terms
        if opts.lesson_store is not None:
            load, writes = split_lesson_store(opts.lesson_store)
            t0 = time.perf_counter()
            for start in range(0, len(load), 100):
                retriever.add(load[start : start + 100], fresh=True)
                log(f"lesson store: {min(start + 100, len(load))} of {len(load)} experiences indexed")
            rows["store"] = {
                "experiences": len(load),
                **await costs.measure(round(time.perf_counter() - t0, 1), writes, f"store of {len(load)}"),
            }
        have = 0
        for size in [] if opts.lesson_store is not None else sorted(set(opts.lesson_sizes)):
            t0 = time.perf_counter()
            while have < size:  # bulk load: experiences of 10 lessons, random unit keys
                n = min(500, (size - have + 9) // 10)
                batch = [
                    Experience(
                        id=f"exp_load_{have // 10 + j}",
                        landmarks=["x"],
                        instruction="x",
                        environment_id=f"scan{j % 90:02d}",
                        lessons=[_synthetic_lesson(have + 10 * j + m, rng, terms) for m in range(10)],
                    )
                    for j in range(n)
                ]
                vecs = [_unit_vectors(e.lessons, embedder.dimension, nprng) for e in batch]
                lessons.upsert(batch, vecs, fresh=True)
                have += 10 * n
            writes = [_reflection_experience(size * 100 + j, rng, terms) for j in range(REAL_WRITES)]
            rows[str(size)] = await costs.measure(round(time.perf_counter() - t0, 1), writes, f"at {size}")
    return {
        "store": "Chroma PersistentClient (hnsw, cosine) via app.adapters.chroma_lessons, one collection per kind",
        "lesson_store": None if opts.lesson_store is None else str(opts.lesson_store),
        "k": LESSON_SHOTS,
        "option_k": BuiltinParams().option_shots,
        "episodes": len(episodes),
        "sizes": rows,
    }


class _LessonCosts:
    """The measurements of `lessons_cost` on a loaded store: queries, reflection writes (removed again after),
    and the policy's steps with and without the store's lessons."""

    def __init__(
        self,
        opts: PerfOptions,
        world: NavigationWorld,
        retriever: Any,
        indexes: tuple[Any, Any],
        episodes: Sequence[Episode],
        log: Log,
    ) -> None:
        from app.core.landmarks import OBJECTS, ROOMS, STRUCTURES

        self.opts, self.world, self.retriever, self.episodes, self.log = opts, world, retriever, episodes, log
        self.experiences, self.lessons = indexes
        self.terms = sorted({t for t in (*ROOMS, *OBJECTS, *STRUCTURES) if t})
        self.rng, self.nprng = random.Random(1), np.random.default_rng(1)  # queries, apart from the load's

    async def measure(self, load_s: float, writes: Sequence[Experience], label: str) -> dict[str, Any]:
        from bench.inprocess import InProcessBackend, build_agent

        retriever, lessons, rng, nprng = self.retriever, self.lessons, self.rng, self.nprng
        dimension = retriever.embedder.dimension
        option_k = BuiltinParams().option_shots
        count, moves = lessons.count(), lessons.kind_count("move")
        query_ms, fresh_ms, write_ms, write_index_ms, option_ms = [], [], [], [], []
        for j in range(50):
            q = nprng.standard_normal((4, dimension)).astype(np.float32)
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            t1 = time.perf_counter()
            got = lessons.query(q, LESSON_SHOTS, "move")
            query_ms.append((time.perf_counter() - t1) * 1000.0)
            assert len(got) == 4 and all(len(h) == min(LESSON_SHOTS, moves) for h in got)
            goals = [f"walk past the {t} number {label}-{j}" for t in rng.sample(list(self.terms), 4)]
            t1 = time.perf_counter()
            retriever.lessons_for(goals, "move", LESSON_SHOTS)
            fresh_ms.append((time.perf_counter() - t1) * 1000.0)
            options = nprng.standard_normal((5, dimension)).astype(np.float32)  # a step's options
            options /= np.linalg.norm(options, axis=1, keepdims=True)
            t1 = time.perf_counter()
            judged = retriever.option_judgments(q[0], options, option_k)
            option_ms.append((time.perf_counter() - t1) * 1000.0)
            assert len(judged) == 5
        from app.adapters.lesson_records import KINDS

        by_kind: dict[str, list[float]] = {kind: [] for kind in KINDS}
        parts: list[str] = []
        for exp in writes:  # what a reflection job writes: a new experience, so fresh
            vectors = retriever.lesson_vectors([exp])
            exp_vec = retriever.vectors([exp])
            t1 = time.perf_counter()
            self.experiences.upsert([exp.retrieval_view()], exp_vec)
            write_index_ms.append((time.perf_counter() - t1) * 1000.0)
            t1 = time.perf_counter()
            lessons.upsert([exp], vectors, fresh=True)
            write_ms.append((time.perf_counter() - t1) * 1000.0)
            parts += self._write_by_kind(exp, vectors[0], by_kind)
        written = [e.id for e in writes] + parts
        lessons.delete(written)
        self.experiences.delete(written)
        cfg = BenchConfig.model_validate(
            {
                "dataset": self.opts.dataset,
                "data_dir": self.opts.data_dir,
                "mode": "in-process",
                "reflection": False,
            }
        )
        # The stop model is fitted once for a store (seconds at 30k judgments), before the first step that asks.
        retriever.stop_model(None, BuiltinParams().stop_model_min_rows)
        # As the service does when it opens a store (app.bootstrap.warm_in_background): the option judgments copied
        # into the process, so a step searches them without a call into Chroma.
        t1 = time.perf_counter()
        warmed = lessons.warm("option")
        warm_s = time.perf_counter() - t1
        agent = build_agent(retriever.embedder, (self.experiences, lessons), None)
        timer = LessonTimer(agent.policies["builtin"], retriever)
        agent.policies["builtin"] = timer  # type: ignore[assignment]
        _records, error = await play(InProcessBackend(self.world, agent), self.episodes, cfg, first_index=0)
        if error:
            raise RuntimeError(error)
        with_p50 = distribution(timer.with_ms)["p50"]
        without_p50 = distribution(timer.without_ms)["p50"]
        row = {
            "lessons": count,
            "load_s": round(load_s, 1),
            "query_ms": distribution(query_ms),
            "lessons_for_uncached_ms": distribution(fresh_ms),
            "option_judgments_per_step_ms": distribution(option_ms),
            "reflection_lesson_write_ms": distribution(write_ms),
            "reflection_experience_write_ms": distribution(write_index_ms),
            "reflection_lesson_write_by_kind_ms": {k: distribution(v) for k, v in by_kind.items() if v},
            "policy_step_with_lessons_ms": distribution(timer.with_ms),
            "policy_step_without_lessons_ms": distribution(timer.without_ms),
            "policy_step_p50_delta_ms": round(with_p50 - without_p50, 2),
            "option_judgments_warmed": warmed,
            "option_warm_s": round(warm_s, 2),
            "lesson_hits_per_step_mean": round(statistics.fmean(timer.hits_mean), 1),
            "steps": len(timer.with_ms),
        }
        self.log(
            f"lessons {label} ({count}): query p50 {row['query_ms']['p50']} ms, write p50 "
            f"{row['reflection_lesson_write_ms']['p50']} ms, policy step +{row['policy_step_p50_delta_ms']} ms"
        )
        return row

    def _write_by_kind(
        self, exp: Experience, vectors: Sequence[np.ndarray], by_kind: dict[str, list[float]]
    ) -> list[str]:
        """Write the experience's lessons again, one kind at a time (each a copy of it holding only that kind's
        lessons, so a call of its own), timing each: what one Chroma call costs with the records a reflection
        gives it. Returns the copies' ids, to remove."""
        ids = []
        for kind, times in by_kind.items():
            keep = [i for i, lesson in enumerate(exp.lessons) if lesson.kind == kind]
            if not keep:
                continue
            part = exp.model_copy(
                update={"id": f"{exp.id}-{kind}", "lessons": [exp.lessons[i] for i in keep]}
            )
            t1 = time.perf_counter()
            self.lessons.upsert([part], [[vectors[i] for i in keep]], fresh=True)
            times.append((time.perf_counter() - t1) * 1000.0)
            ids.append(part.id)
        return ids


class PromptProbe:
    """Wraps the built-in policy: records the LLM prompt's size for each step's context, the share of it that
    is a prefix of the previous step's prompt (what a server's prefix cache can reuse), and the size of the
    NavGPT-style prompt (bench/navgpt_prompt.py) over the same steps; keeps walking (nearest unvisited
    candidate, else the first one) when the policy would stop early, so contexts reach step 15."""

    name = "builtin"

    def __init__(self, inner: Policy) -> None:
        from app.core.prompting import PromptGenerator

        self.inner = inner
        self.generator = PromptGenerator()
        self.sizes: dict[int, list[tuple[int, int, int]]] = {}
        self.reuse: dict[int, list[float]] = {}
        self.navgpt: dict[str, dict[int, list[int]]] = {"full": {}, "repo": {}}
        self._previous = ""
        self._steps: list[Any] = []

    async def decide(self, ctx: DecisionContext) -> Decision:
        import os.path

        from app.core.decider import fallback_action
        from app.core.prompting import prompt_size
        from bench import navgpt_prompt

        step = ctx.step_index + 1
        messages = self.generator.build(ctx, images=False)
        chars, tokens = prompt_size(messages)
        self.sizes.setdefault(step, []).append((chars, tokens, len(ctx.experiences)))
        text = "".join(m.text for m in messages)
        if ctx.step_index == 0:
            self._steps = []
        elif self._previous:
            shared = len(os.path.commonprefix([self._previous, text]))
            self.reuse.setdefault(step, []).append(shared / len(text))
        self._previous = text
        for variant in ("full", "repo"):
            built = navgpt_prompt.build(ctx.instruction, self._steps, ctx.observation, variant=variant)  # type: ignore[arg-type]
            self.navgpt[variant].setdefault(step, []).append(len(built))
        decision = await self.inner.decide(ctx)
        if decision.action.type == "stop" and ctx.step_index + 1 < ctx.max_steps:
            action, _what = fallback_action(ctx)
            if action.type == "stop" and ctx.observation.candidates:
                action = Action.move(ctx.observation.candidates[0].viewpoint_id)
            decision = decision.model_copy(update={"action": action})
        self._steps.append(
            navgpt_prompt.NavStep(ctx.observation, decision.thinking, decision.action.viewpoint_id)
        )
        return decision


async def prompt_sizes(
    opts: PerfOptions, world: NavigationWorld, embedder: Embedder, log: Log
) -> dict[str, Any]:
    """Prompt size of the LLM decider (PromptGenerator, S_R + user message, 2 shots) at steps 1/5/10/15, the
    share of it that repeats the previous step's prompt as a prefix, and the NavGPT-style prompt beside it."""
    from app.adapters.memory_index import InMemoryExperienceIndex
    from app.adapters.memory_lessons import InMemoryLessonIndex
    from bench.inprocess import InProcessBackend, build_agent

    agent = build_agent(embedder, (InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)), None)
    backend = InProcessBackend(world, agent)
    episodes = world.episodes(opts.dataset)
    warm = BenchConfig.model_validate(
        {"dataset": opts.dataset, "data_dir": opts.data_dir, "mode": "in-process"}
    )
    await play(backend, episodes[: opts.prompt_warmup], warm)
    probe = PromptProbe(agent.policies["builtin"])
    agent.policies["builtin"] = probe
    cfg = BenchConfig.model_validate(
        {"dataset": opts.dataset, "data_dir": opts.data_dir, "mode": "in-process", "reflection": False}
    )
    _records, error = await play(
        backend, episodes[opts.prompt_warmup : opts.prompt_warmup + opts.prompt_episodes], cfg, first_index=0
    )
    if error:
        raise RuntimeError(error)
    rows = {}
    for step in PROMPT_STEPS:
        got = probe.sizes.get(step, [])
        if not got:
            continue
        chars = [c for c, _t, _e in got]
        full = probe.navgpt["full"].get(step, [])
        repo = probe.navgpt["repo"].get(step, [])
        reuse = probe.reuse.get(step, [])
        rows[str(step)] = {
            "contexts": len(got),
            "chars_mean": round(statistics.fmean(chars), 1),
            "chars_max": max(chars),
            "tokens_mean": round(statistics.fmean(t for _c, t, _e in got), 1),
            "tokens_max": max(t for _c, t, _e in got),
            "experiences_mean": round(statistics.fmean(e for _c, _t, e in got), 2),
            "prefix_share_mean": round(statistics.fmean(reuse), 4) if reuse else None,
            "prefix_share_min": round(min(reuse), 4) if reuse else None,
            "navgpt_full_chars_mean": round(statistics.fmean(full), 1) if full else None,
            "navgpt_repo_chars_mean": round(statistics.fmean(repo), 1) if repo else None,
            "ratio_to_navgpt_full": round(statistics.fmean(chars) / statistics.fmean(full), 3)
            if full
            else None,
            "ratio_to_navgpt_repo": round(statistics.fmean(chars) / statistics.fmean(repo), 3)
            if repo
            else None,
        }
    later = [x for step, xs in probe.reuse.items() if step >= 2 for x in xs]
    log(f"prompt sizes: {json.dumps(rows)}")
    return {
        "method": "characters of the system + user message text from app.core.prompting.PromptGenerator (images "
        "off); approx tokens = ceil(chars / 4), the rule of thumb of app.core.prompting.prompt_size; prefix "
        "share = characters this prompt shares as a prefix with the previous step's prompt / its characters; "
        "NavGPT-style = bench/navgpt_prompt.py over the same steps (full: every observation in full; repo: past "
        "observations as summaries, scratchpad cut to 7,000 characters, as the NavGPT repository does)",
        "warmup_episodes": opts.prompt_warmup,
        "store_size": agent.retriever.index.count(),
        "prefix_share_from_step_2_mean": round(statistics.fmean(later), 4) if later else None,
        "steps": rows,
    }


async def run_perf(
    opts: PerfOptions, *, world: NavigationWorld | None = None, log: Log = print
) -> dict[str, Any]:
    """The selected parts, in one document (`world`: the dataset's, when the caller opened it already)."""
    world = world or open_world(opts.dataset, opts.data_dir)
    set_torch_threads(opts.torch_threads)
    embedder = await asyncio.to_thread(load_embedder)
    result: dict[str, Any] = {
        "dataset": opts.dataset,
        "cpu_count": os.cpu_count(),
        "started_at": time.time(),
        "load_avg_at_start": list(os.getloadavg()),
    }
    if "prompt" in opts.parts:
        result["prompt_size"] = await prompt_sizes(opts, world, embedder, log)
    if "retrieval" in opts.parts:
        result["retrieval"] = await asyncio.to_thread(retrieval, opts, embedder, log)
    if "lessons" in opts.parts:
        result["lessons"] = await lessons_cost(opts, world, embedder, log)
    if "throughput" in opts.parts:
        result["throughput_builtin"] = await throughput(opts, world, llm=False, log=log)
    if "llm" in opts.parts:
        result["throughput_llm"] = await throughput(opts, world, llm=True, log=log)
    if "overhead" in opts.parts:
        result["http_vs_in_process"] = await overhead(opts, world, log)
    result["load_avg_at_end"] = list(os.getloadavg())
    return result


def _ratio_line(block: dict[str, Any], target: float, robots: int) -> str:
    """Whether `robots` robots reach `target`× one robot's steps/s (the throughput targets)."""
    row = block["robots"].get(str(robots))
    if row is None:
        return f"No run with {robots} robots, so the {target}× target at {robots} robots is not measured."
    got = row["speedup_vs_1"]
    verdict = "meets" if got is not None and got >= target else "misses"
    return f"{robots} robots reach {got}× one robot's steps/s: {verdict} the target of {target}×."


def perf_markdown(result: dict[str, Any]) -> str:
    """perf.md: the same figures as tables."""
    load = ", ".join(f"{x:.1f}" for x in result.get("load_avg_at_start", []))
    lines = [
        f"# Performance figures ({result['dataset']}, {result['cpu_count']} CPUs)",
        "",
        f"Machine load average (1/5/15 min) when the measurement started: {load}.",
        "",
    ]
    for key, title, target, robots in (
        ("throughput_builtin", "Built-in policy over HTTP", 1.6, 8),
        ("throughput_llm", "LLM policy over HTTP against the fake OpenAI-compatible server", 20.0, 32),
    ):
        block = result.get(key)
        if not block:
            continue
        delay = f", answers after {block['llm_delay_ms']:.0f} ms" if block.get("llm_delay_ms") else ""
        lines += [
            f"## {title}{delay}",
            "",
            "| robots | episodes | steps | wall (s) | steps/s | × one robot | step p50 (ms) | step p99 (ms) | "
            "mean http / service / policy / llm (ms) | session start p50 (ms) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for n, row in sorted(block["robots"].items(), key=lambda kv: int(kv[0])):
            split = row["step_split_mean_ms"]
            lines.append(
                f"| {n} | {row['episodes']} | {row['steps']} | {row['wall_s']:.2f} | {row['steps_per_s']:.2f} | "
                f"{row['speedup_vs_1']} | {row['step_wall_ms']['p50']:.1f} | {row['step_wall_ms']['p99']:.1f} | "
                f"{split['http']:.1f} / {split['service']:.1f} / {split['policy']:.1f} / {split['llm']:.1f} | "
                f"{row['session_start_ms']['p50']:.1f} |"
            )
        lines += ["", _ratio_line(block, target, robots), ""]
    ov = result.get("http_vs_in_process")
    if ov:
        lines += [
            "## HTTP vs in-process (same episodes, reflection on, one robot)",
            "",
            f"{ov['episodes']} episodes: in-process {ov['in_process_s']:.2f} s, HTTP {ov['http_s']:.2f} s, ratio "
            f"{ov['ratio']:.2f} (target ≤ 1.3); identical trajectories {ov['identical_trajectories']}/{ov['episodes']}.",
            "",
        ]
    rt = result.get("retrieval")
    if rt:
        lines += [
            f"## Retrieval latency ({rt['store']}, k = {rt['k']})",
            "",
            "| experiences | load (s) | index p50 (ms) | index p99 (ms) | unfiltered p50 (ms) | "
            "unfiltered p99 (ms) | with embedding p50 (ms) | with embedding p99 (ms) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for _size, row in sorted(rt["sizes"].items(), key=lambda kv: int(kv[0])):
            lines.append(
                f"| {row['count']} | {row['load_s']:.1f} | {row['index_query_ms']['p50']:.2f} | "
                f"{row['index_query_ms']['p99']:.2f} | {row['unfiltered_query_ms']['p50']:.2f} | "
                f"{row['unfiltered_query_ms']['p99']:.2f} | {row['retriever_ms']['p50']:.2f} | "
                f"{row['retriever_ms']['p99']:.2f} |"
            )
        lines += [
            "",
            "index = ChromaExperienceIndex.query (the collection holds active experiences only, so no "
            "metadata filter); unfiltered = the raw collection query; with embedding = "
            "ExperienceRetriever.retrieve_sync "
            "(uncached MiniLM query embedding + index query). Target: under 20 ms p50 at 100k.",
            "",
        ]
    ls = result.get("lessons")
    if ls:
        lines += [
            f"## Lessons ({ls['store']}, k = {ls['k']}, policy over {ls['episodes']} episodes)",
            "",
            "| lessons | load (s) | query p50 (ms) | query p99 | with embedding p50 (ms) | option judgments "
            "per step p50 (ms) | lesson write p50 (ms) | lesson write p99 | experience write p50 (ms) | policy step "
            "p50 with / without (ms) | Δ p50 (ms) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for size, row in sorted(ls["sizes"].items(), key=lambda kv: int(kv[0]) if kv[0].isdigit() else -1):
            options = row.get("option_judgments_per_step_ms", {}).get("p50", float("nan"))
            what = (
                row["lessons"]
                if size.isdigit()
                else f"{row['lessons']} (real: {row['experiences']} experiences)"
            )
            lines.append(
                f"| {what} | {row['load_s']:.1f} | {row['query_ms']['p50']:.2f} | "
                f"{row['query_ms']['p99']:.2f} | {row['lessons_for_uncached_ms']['p50']:.2f} | {options:.2f} | "
                f"{row['reflection_lesson_write_ms']['p50']:.2f} | {row['reflection_lesson_write_ms']['p99']:.2f} | "
                f"{row['reflection_experience_write_ms']['p50']:.2f} | "
                f"{row['policy_step_with_lessons_ms']['p50']:.2f} / {row['policy_step_without_lessons_ms']['p50']:.2f}"
                f" | {row['policy_step_p50_delta_ms']:+.2f} |"
            )
        by_kind = {
            size: row["reflection_lesson_write_by_kind_ms"]
            for size, row in ls["sizes"].items()
            if row.get("reflection_lesson_write_by_kind_ms")
        }
        if by_kind:
            lines.append("")
        for size, kinds in by_kind.items():
            each = ", ".join(f"{kind} {d['p50']:.2f}" for kind, d in kinds.items())
            lines.append(f"- {size}: the lesson write one kind per call, p50 (ms): {each}")
        for size, row in ls["sizes"].items():
            if "option_warm_s" in row:
                lines.append(
                    f"- {size}: before the policy's steps, {row['option_judgments_warmed']} option judgments copied "
                    f"into the process in {row['option_warm_s']:.2f} s"
                )
        lines += [
            "",
            "query = ChromaLessonIndex.query of one session's 4 sub-instructions at once; with embedding = "
            "ExperienceRetriever.lessons_for, uncached; option judgments per step = "
            "ExperienceRetriever.option_judgments of 5 options at once (k as the policy asks); lesson write = "
            "ChromaLessonIndex.upsert of one reflection's experience with 27 lessons (12 option, 8 stop-state); "
            "experience write = its ChromaExperienceIndex.upsert; policy step = BuiltinPolicy.decide on the same "
            "context with the store's lessons, option judgments and stop model (fitted before the first step; the "
            "option judgments copied into the process first, as the service does when it opens a store, while the "
            "option judgments per step figure is taken before, from Chroma) and with none (both orders in turn); the lesson "
            "write one kind per call = the same lessons written "
            "again, each kind in a call of its own. Lessons "
            "are 45 % option judgments, 30 % stop-state judgments, 20 % move and 5 % stop lessons, each move "
            "lesson with its look vectors, random unit keys and short texts (a real store differs in both); a real "
            f"store's row is a fill's experiences ({REAL_WRITES} of them written as reflections) with their own "
            "lessons, embedded. Targets: query < 20 ms p50, write < 50 ms p50, policy +≤ 5 ms at 100k.",
            "",
        ]
    ps = result.get("prompt_size")
    if ps:
        lines += [
            "## Prompt size of the LLM decider",
            "",
            f"Method: {ps['method']}. Store of {ps['store_size']} experiences after {ps['warmup_episodes']} "
            "warm-up episodes.",
            "",
            "| step | contexts | chars (mean) | chars (max) | tokens ≈ (mean) | tokens ≈ (max) | shots | "
            "prefix of the previous step's prompt (mean / min) | NavGPT-style full (chars) | ours / full | "
            "NavGPT-style repo (chars) | ours / repo |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]

        def pct(x: float | None) -> str:
            return "–" if x is None else f"{100 * x:.1f}%"

        def num(x: float | None, fmt: str = ".0f") -> str:
            return "–" if x is None else format(x, fmt)

        for step, row in sorted(ps["steps"].items(), key=lambda kv: int(kv[0])):
            lines.append(
                f"| {step} | {row['contexts']} | {row['chars_mean']:.0f} | {row['chars_max']} | "
                f"{row['tokens_mean']:.0f} | {row['tokens_max']} | {row['experiences_mean']:.1f} | "
                f"{pct(row.get('prefix_share_mean'))} / {pct(row.get('prefix_share_min'))} | "
                f"{num(row.get('navgpt_full_chars_mean'))} | {num(row.get('ratio_to_navgpt_full'), '.2f')} | "
                f"{num(row.get('navgpt_repo_chars_mean'))} | {num(row.get('ratio_to_navgpt_repo'), '.2f')} |"
            )
        lines.append("")
    return "\n".join(lines)
