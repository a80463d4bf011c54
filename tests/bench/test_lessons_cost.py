"""`sevln bench perf --only lessons`: a real Chroma store filled with lessons in a reflection's mix, timed for the
lesson query, a reflection's write and the policy's per-step time with those lessons against none."""

from __future__ import annotations

import asyncio
import random
from collections import Counter
from typing import Any

import numpy as np

from app.sim.synthetic import SyntheticWorld
from bench.perf import PerfOptions, _reflection_experience, _synthetic_lesson, _unit_vectors, lessons_cost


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
    assert row["query_ms"]["n"] == 50 and row["steps"] > 0
    assert (
        row["policy_step_with_lessons_ms"]["n"] == row["policy_step_without_lessons_ms"]["n"] == row["steps"]
    )
    assert row["lesson_hits_per_step_mean"] > 0  # the policy was given lessons to vote with
