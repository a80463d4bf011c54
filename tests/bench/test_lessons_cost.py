"""`sevln bench perf --only lessons`: a real Chroma store filled with lessons in a reflection's mix, timed for the
lesson query, a reflection's write and the policy's per-step time with those lessons against none."""

from __future__ import annotations

import asyncio
import random
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.sim.synthetic import SyntheticWorld
from bench.harness import write_experiences
from bench.perf import (
    REAL_WRITES,
    PerfOptions,
    _reflection_experience,
    _synthetic_lesson,
    _unit_vectors,
    lessons_cost,
    perf_markdown,
)

pytestmark = pytest.mark.slow  # slow: real stores of thousands of lessons, seconds each


def test_synthetic_lessons_come_in_the_mix_a_fill_writes_and_with_vectors_of_their_kinds_width() -> None:
    rng = random.Random(0)
    mix = Counter(_synthetic_lesson(i, rng, ["door", "stairs", "kitchen", "hall"]).kind for i in range(200))
    assert mix == {"option": 90, "stop_state": 60, "move": 40, "stop": 10}
    written = _reflection_experience(0, rng, ["door", "stairs", "kitchen", "hall"])
    assert Counter(lesson.kind for lesson in written.lessons) == {
        "option": 12,
        "stop_state": 8,
        "move": 5,
        "stop": 2,
    }
    widths = {
        lesson.kind: len(vec)
        for lesson, vec in zip(
            written.lessons, _unit_vectors(written.lessons, 8, np.random.default_rng(0)), strict=True
        )
    }
    assert widths == {"option": 16, "stop_state": 3, "move": 24, "stop": 8}  # a move lesson: key and 2 looks


def test_the_lessons_figure_times_a_real_store_at_each_size(world: SyntheticWorld, embedder: Any) -> None:
    opts = PerfOptions(dataset="synthetic:test", lesson_sizes=[500], lesson_episodes=1)
    result = asyncio.run(lessons_cost(opts, world, embedder, lambda _line: None))
    row = result["sizes"]["500"]
    assert row["lessons"] == 500  # the writes timed were removed again
    assert row["reflection_lesson_write_ms"]["n"] == 30 and row["reflection_lesson_write_ms"]["p50"] > 0
    # the same write one kind per Chroma call, each kind once per reflection (its copies removed again too)
    by_kind = row["reflection_lesson_write_by_kind_ms"]
    assert set(by_kind) == {"move", "stop", "option", "stop_state"}
    assert all(d["n"] == 30 and d["p50"] > 0 for d in by_kind.values())
    markdown = perf_markdown({"dataset": "synthetic:test", "cpu_count": 2, "lessons": result})
    assert (
        f"- 500: the lesson write one kind per call, p50 (ms): move {by_kind['move']['p50']:.2f}, "
        in markdown
    )
    assert row["query_ms"]["n"] == 50 and row["steps"] > 0
    assert (
        row["policy_step_with_lessons_ms"]["n"] == row["policy_step_without_lessons_ms"]["n"] == row["steps"]
    )
    assert row["lesson_hits_per_step_mean"] > 0  # the policy was given lessons to vote with
    # the timed steps ran after the option judgments were copied into the process, as the service does: 9 in 20
    # are options
    assert row["option_judgments_warmed"] == 225 and row["option_warm_s"] >= 0
    assert "- 500: before the policy's steps, 225 option judgments copied into the process in" in markdown


def test_an_in_process_run_copies_a_loaded_store_option_judgments_into_the_process(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    """`--store-from` loads a store as the service opens one: its option judgments copied into the process
    before the first episode, so frozen runs' steps search them as the service's do."""
    from app.adapters.chroma_lessons import ChromaLessonIndex
    from bench.inprocess import InProcessBackend, build_agent, make_index

    rng = random.Random(5)
    experiences = [_reflection_experience(i, rng, ["kitchen", "sofa", "stairs", "door"]) for i in range(3)]
    agent = build_agent(embedder, make_index(embedder, tmp_path), None)
    backend = InProcessBackend(world, agent)
    assert asyncio.run(backend.load(experiences)) == 3
    lessons = agent.retriever.lessons
    assert isinstance(lessons, ChromaLessonIndex)
    options = [lesson for e in experiences for lesson in e.lessons if lesson.kind == "option"]
    resident = lessons._resident
    assert resident is not None and resident.ready
    held = [h for h in resident._hits if h is not None]
    assert sorted(h.lesson.model_dump_json() for h in held) == sorted(
        lesson.model_dump_json() for lesson in options
    )


def test_the_lessons_figure_measures_a_fills_own_store_writing_its_last_experiences_as_reflections(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    rng = random.Random(3)
    terms = ["kitchen", "sofa", "stairs", "door", "bedroom", "table"]
    experiences = [_reflection_experience(i, rng, terms) for i in range(REAL_WRITES + 4)]
    store = tmp_path / "experiences.jsonl"
    write_experiences(store, experiences)
    opts = PerfOptions(dataset="synthetic:test", lesson_store=store, lesson_sizes=[500], lesson_episodes=1)
    result = asyncio.run(lessons_cost(opts, world, embedder, lambda _line: None))
    assert list(result["sizes"]) == ["store"] and result["lesson_store"] == str(store)  # no synthetic sizes
    row = result["sizes"]["store"]
    assert row["experiences"] == 4 and row["lessons"] == sum(len(e.lessons) for e in experiences[:4])
    assert row["reflection_lesson_write_ms"]["n"] == REAL_WRITES and row["steps"] > 0
    assert "real: 4 experiences" in perf_markdown(
        {"dataset": "synthetic:test", "cpu_count": 2, "lessons": result}
    )


def test_perf_refuses_a_lesson_store_it_cannot_measure_with_a_sentence(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from app.cli import cli

    small = tmp_path / "small.jsonl"
    rng = random.Random(0)
    write_experiences(small, [_reflection_experience(i, rng, ["door", "sofa", "stairs"]) for i in range(3)])
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"not": "an experience"}\n')
    for path, says in ((small, "holds 3 experiences"), (bad, "line 1 is not an experience")):
        got = CliRunner().invoke(cli, ["bench", "perf", "--only", "lessons", "--lesson-store", str(path)])
        text = re.sub(r"[\s│╭╮╰╯─]+", " ", got.output)  # the error box's borders and line breaks
        assert got.exit_code == 2 and says in text, got.output
