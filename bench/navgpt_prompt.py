"""A NavGPT-style prompt builder, for measuring prompt size only (`sevln bench perf --only prompt`).

NavGPT (Zhou et al., "NavGPT: Explicit Reasoning in Vision-and-Language Navigation with Large Language Models",
AAAI 2024; repository GengzeZhou/NavGPT) drives the LLM with a ReAct loop: a task description, the instruction,
the initial observation, then for every step taken so far "Thought / Action / Action Input / Observation", where
an observation of a viewpoint lists, for each of 8 heading sectors relative to the agent, the sector's caption,
the objects within 3 m (relative heading and distance) and the navigable viewpoints in it (id, relative heading,
distance). This module re-creates that format in its own words and code over the same text perception our
agent gets (NavGPT's own captions: `app/sim/r2r.py` reads them), so both prompts are measured on the same
episodes. It is never sent to a model and is not part of the service.

Two variants:

- ``full``: every step's observation in full (the form the prompt-size comparison uses: the full
  observation text of every visited place);
- ``repo``: what the repository's agent assembles: past observations shortened to the one-line panorama summary
  ("Scene from the viewpoint is a ..."), only the latest in full, and the scratchpad cut to its last 7,000
  characters (their MAX_SCRATCHPAD_LENGTH).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from app.core.geometry import relative_heading
from app.core.observation import Observation

Variant = Literal["full", "repo"]
SCRATCHPAD_CHARS = 7000  # the repository's cut of the agent scratchpad (characters, from the end)
SECTORS = ("Front", "Front Right", "Right", "Rear Right", "Rear", "Rear Left", "Left", "Front Left")

# The task description: the same points as NavGPT's single-action GPT-4 prompt (role, graph navigation, the
# observation format, orientation convention, stop rule, the one tool, the ReAct format), in our words.
SYSTEM = """\
You are an embodied agent that follows a natural-language instruction to move through an indoor environment. \
You travel between the fixed viewpoints of a navigation graph and should reach the viewpoint the instruction \
describes in as few steps as possible.

At the start you receive the instruction, which describes the whole route: what you will observe and what to \
do at each point. At every step you are at one viewpoint and receive the history of the steps you took so far \
(your earlier "Thought", "Action", "Action Input" and "Observation" entries after "Begin!") and the observation \
of the current viewpoint: a description of the scene in each direction, the objects within 3 meters, and the \
navigable viewpoints with their direction and distance.
Orientations run from -180 to 180 degrees: 0 is straight ahead, "right 90" is to your right, "left 90" to your \
left and "right 180" or "left 180" behind you.

Move by choosing one of the navigable viewpoints. Explore, but avoid going back to viewpoints you already \
visited: compare the navigable viewpoint IDs with the IDs in your earlier "Action Input" entries. Your goal is \
to stop within 3 meters of the destination; when you see the destination but the target object is not within \
3 meters, move closer first.
At each step, decide:
(1) Given the current observation and the history, have you reached the destination? If so, stop by writing \
'Final Answer: Finished!'.
(2) If not, where are you along the route, and which navigable viewpoint comes next? Use the action_maker tool \
with that viewpoint's ID.
Explain your reasoning in the Thought section.

The tool you can use:
action_maker: moves you to an adjacent viewpoint. Its input is the ID of the viewpoint you want to go to, for \
example:
Action: action_maker
Action Input: "4a153b13a3f6424784cb8e5dabbb3a2c".

Every viewpoint has a unique ID. Use only IDs that are listed; never make one up.

----
From here on, keep to this format:

Instruction: the instruction describing the whole route
Initial Observation: what you observe at the start
Thought: what to do next, and why
Action: the action to take, which must be one of [action_maker]
Action Input: "Viewpoint ID"
Observation: what the action returned
... (Thought / Action / Action Input / Observation repeat as often as needed)
Thought: I have reached the destination and can stop.
Final Answer: Finished!
----

Begin!
"""


@dataclass(frozen=True)
class NavStep:
    """One step already taken: where the agent stood, what it thought, where it moved."""

    observation: Observation
    thought: str
    target: str | None  # the viewpoint moved to; None = stopped


def _side(deg: float) -> str:
    return f"left {-deg:.2f}" if deg < 0 else f"right {deg:.2f}"


def _wrap_deg(deg: float) -> float:
    while deg > 180.0:
        deg -= 360.0
    while deg <= -180.0:
        deg += 360.0
    return deg


def _sector(rel_deg: float) -> int:
    """Index into SECTORS of a relative heading in degrees (Front = -22.5..22.5, clockwise)."""
    return int(((rel_deg + 22.5) % 360.0) // 45.0)


def observation_text(obs: Observation) -> str:
    """One viewpoint as NavGPT writes it: per heading sector the caption, the objects within 3 m and the
    navigable viewpoints, directions relative to the agent."""
    captions: dict[int, list[str]] = {}
    for view in obs.views:
        rel = math.degrees(relative_heading(view.heading, obs.heading))
        captions.setdefault(_sector(rel), []).append((view.text or "").strip())
    objects: dict[int, dict[str, str]] = {}
    for obj in obs.objects:
        if obj.heading is None:
            continue
        rel = math.degrees(relative_heading(obj.heading, obs.heading))
        dist = f", {obj.distance:.2f}m" if obj.distance is not None else ""
        objects.setdefault(_sector(rel), {})[obj.name] = f"{_side(rel)}{dist}"
    navigable: dict[int, dict[str, str]] = {}
    for cand in obs.candidates:
        rel = math.degrees(relative_heading(cand.heading, obs.heading))
        dist = f", {cand.distance:.2f}m" if cand.distance is not None else ""
        navigable.setdefault(_sector(rel), {})[cand.viewpoint_id] = f"{_side(rel)}{dist}"
    blocks = []
    for i, name in enumerate(SECTORS):
        low, high = _wrap_deg(i * 45.0 - 22.5), _wrap_deg(i * 45.0 + 22.5)
        caption = " ".join(c for c in captions.get(i, []) if c) or "nothing described"
        block = f"{name}, range ({_side(low)} to {_side(high)}): \n'{caption}'"
        block += f"\n{name} Objects in 3m: {objects.get(i, 'None')}"
        block += f"\n{name} Navigable Viewpoints:{navigable.get(i, ' None')}"
        blocks.append(block)
    return "\n\tCurrent Viewpoint:\n" + "\n".join(blocks)


def summary_text(obs: Observation, turned: str) -> str:
    """The short history form of a past observation: the turn, then the panorama summary."""
    summary = (obs.description or "").strip() or "place with no summary"
    return f'{turned}\nCurrent viewpoint "{obs.viewpoint_id}": Scene from the viewpoint is a {summary}'


def _turned(before: Observation, after: Observation) -> str:
    turn = math.degrees(relative_heading(after.heading, before.heading))
    start, end = _wrap_deg(math.degrees(before.heading)), _wrap_deg(math.degrees(after.heading))
    return f"Turn heading direction {turn:.2f} degrees from {_side(start)} to {_side(end)}."


def build(
    instruction: str, steps: Sequence[NavStep], current: Observation, *, variant: Variant = "full"
) -> str:
    """The whole prompt NavGPT's agent would send at this step (system part + instruction + ReAct scratchpad).

    ``steps`` are the steps taken so far, oldest first; ``current`` is the observation after the last of them
    (the start observation when ``steps`` is empty)."""
    first = steps[0].observation if steps else current
    observations = [s.observation for s in steps[1:]] + ([current] if steps else [])
    entries: list[str] = []
    for i, (step, seen) in enumerate(zip(steps, observations, strict=True)):
        last = i == len(steps) - 1
        if variant == "full" or last:
            shown = observation_text(seen)
        else:
            shown = summary_text(seen, _turned(step.observation, seen))
        thought = step.thought.strip() or "I should move on along the instruction."
        entries.append(
            f' {thought}\nAction: action_maker\nAction Input: "{step.target or ""}"\nObservation: {shown}\nThought:'
        )
    scratchpad = "".join(entries)
    if variant == "repo":
        scratchpad = scratchpad[-SCRATCHPAD_CHARS:]
        initial = (
            observation_text(first)
            if not steps
            else summary_text(first, "Navigation start, no actions taken yet.")
        )
    else:
        initial = observation_text(first)
    return (
        f"{SYSTEM}\nInstruction: {instruction.strip()}\nInitial Observation: {initial}\n"
        f"Thought: I should start navigation according to the instruction,{scratchpad}"
    )
