"""LLM cost along reference paths: the LLM decider asked at every step of each episode's reference path.

A small model stops at once (option A is always stop), so a benchmark run of the llm policy measures almost only
first steps, where no prompt prefix can be reused. This walks each episode's reference path instead, whatever the
LLM answers, and asks the decider at every place on it: the calls a session makes when it keeps going, in order,
with nothing else between them. Each call's wall time is written out; the server's log tells what it reused.
It only uses the decider's public pieces, so the same file measures an older tree too:

    PYTHONPATH=<tree> python bench/llm_walk.py --llm-base-url http://127.0.0.1:8080/v1 --llm-model smollm2 \
        --dataset r2r:val_unseen --episodes 3 --out walk.json

`--interleave` walks the episodes round-robin instead, one step of each in turn, as a server sees concurrent
sessions: whether it keeps several prefixes (llama-cpp-python's `--cache true`) then decides what it reuses.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

from app.adapters.openai_chat import OpenAIChatModel
from app.core.decider import MultiStepDecider
from app.core.decision import Action
from app.core.experience import Experience
from app.core.perception import scene_description
from app.core.policy import DecisionContext
from app.core.prompting import PromptGenerator, prompt_size
from app.core.topological_map import VerbalTopologicalMap
from app.sim.worlds import open_world


def shots(path: Path | None, episode_index: int, n: int = 2) -> list[tuple[Experience, float]]:
    """The session's retrieved experience: `n` experiences of a fill run's experiences.jsonl, different for each
    episode (lines n·i … n·i + n − 1), fixed within it, as a session's retrieval is."""
    if path is None:
        return []
    with path.open() as f:
        lines = [line for i, line in enumerate(f) if n * episode_index <= i < n * episode_index + n]
    return [(Experience.model_validate_json(line), 0.8) for line in lines]


class _Walk:
    """One episode's walk along its reference path: the session's map, heading and retrieved experience."""

    def __init__(self, world: Any, episode: Any, retrieved: list[tuple[Experience, float]], max_steps: int):
        self.world, self.episode, self.retrieved = world, episode, retrieved
        self.vmap = VerbalTopologicalMap()
        self.heading = episode.heading
        self.path = episode.path[:max_steps]

    async def step(self, decider: MultiStepDecider, step: int) -> dict[str, Any]:
        """Ask the decider at the step-th place of the path, then move on along the path whatever it said."""
        vp, episode = self.path[step], self.episode
        obs = self.world.observe(episode.scan, vp, self.heading)
        self.vmap.observe(obs, scene_description(obs))
        ctx = DecisionContext(
            step_index=step,
            instruction=episode.instruction,
            landmarks=[],
            observation=obs,
            map=self.vmap,
            experiences=self.retrieved,
            max_steps=15,
        )
        chars, _tokens = prompt_size(PromptGenerator().build(ctx, images=False))
        t0 = time.perf_counter()
        decision = await decider.decide(ctx)
        wall = time.perf_counter() - t0
        row: dict[str, Any] = {"episode": episode.id, "step": step + 1, "wall_s": round(wall, 3)}
        row["prompt_chars"] = chars
        usage = getattr(decision, "usage", None)
        if usage is not None:
            row["usage"] = usage.model_dump()
        nxt = self.path[step + 1] if step + 1 < len(self.path) else None
        chosen = next((c for c in obs.candidates if c.viewpoint_id == nxt), None)
        action = Action.move(nxt) if nxt is not None else Action.stop()
        self.vmap.record(decision.model_copy(update={"action": action}))
        if chosen is not None:
            self.heading = (self.heading + chosen.heading) % (2 * math.pi)
        return row


async def walk(
    base_url: str,
    model: str,
    dataset: str,
    episodes: int,
    max_steps: int,
    experiences: Path | None = None,
    interleave: bool = False,
) -> dict[str, Any]:
    """Per call: episode, step, wall seconds, prompt characters; the decider's own usage where it has one.
    With ``interleave`` the episodes are walked round-robin, one step of each in turn: the calls a server sees
    from as many concurrent sessions, where every call follows another session's."""
    world = open_world(dataset)
    calls: list[dict[str, Any]] = []
    async with OpenAIChatModel(base_url, model, timeout=300.0, max_retries=1) as llm:
        decider = MultiStepDecider(llm, PromptGenerator(), repair_rounds=0)
        walks = [
            _Walk(world, episode, shots(experiences, index), max_steps)
            for index, episode in enumerate(world.episodes(dataset)[:episodes])
        ]
        if interleave:
            for step in range(max(len(w.path) for w in walks)):
                for w in walks:
                    if step < len(w.path):
                        calls.append(await w.step(decider, step))
        else:
            for w in walks:
                for step in range(len(w.path)):
                    calls.append(await w.step(decider, step))
    later = [c["wall_s"] for c in calls if c["step"] >= 2]
    return {
        "dataset": dataset,
        "episodes": episodes,
        "experiences": str(experiences) if experiences else None,
        "interleave": interleave,
        "calls": calls,
        "wall_s_p50": statistics.median(c["wall_s"] for c in calls) if calls else None,
        "wall_s_p50_from_step_2": statistics.median(later) if later else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--llm-base-url", required=True)
    parser.add_argument("--llm-model", required=True)
    parser.add_argument("--dataset", default="r2r:val_unseen")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=15)
    parser.add_argument(
        "--experiences", type=Path, help="a fill run's experiences.jsonl: 2 shots per episode"
    )
    parser.add_argument(
        "--interleave", action="store_true", help="one step of each episode in turn (concurrent sessions)"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    result = asyncio.run(
        walk(
            args.llm_base_url,
            args.llm_model,
            args.dataset,
            args.episodes,
            args.max_steps,
            args.experiences,
            args.interleave,
        )
    )
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}: {len(result['calls'])} calls, p50 {result['wall_s_p50']} s")


if __name__ == "__main__":
    main()
