"""Instruction parsing for the built-in policy: sub-instructions with direction cues and a stop target."""

from __future__ import annotations

import re
from dataclasses import dataclass

_MOTION = (
    "turn|go|walk|head|enter|exit|leave|stop|wait|continue|take|climb|proceed|move|make|pass|keep|follow|"
    "veer|bear|descend|ascend|step|cross|travel|stand|come|face|pause"
)
_SPLIT = re.compile(
    rf"(?:[.;!?]+\s*|,?\s+then\s+|,?\s+and\s+(?=(?:{_MOTION})\b)|,\s+(?=(?:{_MOTION})\b)|\s+before\s+|\s+until\s+)",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class SubInstruction:
    """One clause of the instruction with what it says about direction and stopping."""

    text: str
    turn: float | None  # wanted relative heading in degrees (left −90, right +90, around 180, straight 0)
    vertical: str | None  # "up" / "down" for stairs
    stop: bool  # the clause tells the agent to stop / wait here

    @property
    def target_text(self) -> str:
        """The clause without its leading motion words, for matching against captions."""
        return _LEAD.sub("", self.text).strip() or self.text


_LEAD = re.compile(
    r"^(?:(?:please|now|and|then|once|you|will|should|to|your|the)\s+)*"
    rf"(?:(?:{_MOTION})\w*\s+)?(?:(?:left|right|around|straight|forward|ahead|up|down|into|through|past|to|"
    r"towards?|and|the|a|out|of|in|on|at|by|next|slightly|slight)\s+)*",
    re.IGNORECASE,
)


def _turn(text: str) -> float | None:
    t = text.lower()
    if re.search(r"\b(turn(ing)?\s+around|turn\s+back|behind\s+you|180|u-?turn|about\s+face)\b", t):
        return 180.0
    slight = re.search(r"\b(slight(ly)?|veer|bear|half)\b", t) is not None
    m = re.search(r"\b(left|right)\b", t)
    if m and not re.search(r"\b(on|to)\s+(your|the)\s+(left|right)\b(?!\s+(and|then))", t[: m.end() + 1]):
        return (-45.0 if slight else -90.0) if m.group(1) == "left" else (45.0 if slight else 90.0)
    if m and re.search(r"\b(turn|go|walk|head|make|take|veer|bear)\w*\s+(\w+\s+){0,2}(left|right)\b", t):
        return -90.0 if m.group(1) == "left" else 90.0
    if re.search(r"\b(straight|forward|ahead|continue|down\s+the\s+(hall|hallway|corridor))\b", t):
        return 0.0
    return None


def _vertical(text: str) -> str | None:
    t = text.lower()
    if not re.search(r"\b(stairs?|steps|staircase|stairway|floor|level)\b", t):
        return None
    if re.search(r"\b(up|upstairs|climb|ascend|top)\b", t):
        return "up"
    if re.search(r"\b(down|downstairs|descend|bottom)\b", t):
        return "down"
    return None


def _is_stop(text: str) -> bool:
    return (
        re.search(r"\b(stop|wait|stand|halt|pause|you\s+are\s+done|end\s+(at|in|by))\b", text.lower())
        is not None
    )


_DIRECTION_ONLY = re.compile(
    r"^(?:left|right|around|straight|forward|ahead|back|up|down|again|here|slightly|a|the|\\W)*$", re.I
)


def _bare(sub: SubInstruction) -> bool:
    """A clause that only turns ("turn left") and should join the clause after it."""
    return not sub.stop and _DIRECTION_ONLY.match(_LEAD.sub("", sub.text + " ").strip()) is not None


def split_instruction(instruction: str) -> list[SubInstruction]:
    """Clauses in order; the last one is marked as the stop target when no clause says stop."""
    parts = [p.strip(" ,") for p in _SPLIT.split(instruction) if p and p.strip(" ,")]
    subs: list[SubInstruction] = []
    pending: SubInstruction | None = None
    for part in parts:
        sub = SubInstruction(part, _turn(part), _vertical(part), _is_stop(part))
        if pending is not None:
            sub = SubInstruction(
                f"{pending.text} and {sub.text}",
                pending.turn if pending.turn is not None else sub.turn,
                pending.vertical or sub.vertical,
                sub.stop,
            )
            pending = None
        if _bare(sub):
            pending = sub
            continue
        subs.append(sub)
    if pending is not None:
        subs.append(pending)
    if not subs:
        subs = [SubInstruction(instruction.strip() or "go forward", None, None, True)]
    return subs
