"""The decision-making interface shared by the built-in policy and the LLM decider."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from app.core.decision import Decision
from app.core.experience import Experience
from app.core.observation import Observation
from app.core.ports import LessonHit
from app.core.stopping import StopModel
from app.core.topological_map import VerbalTopologicalMap


class OptionJudge(Protocol):
    """Finds option judgments for the options of one step (they differ at every step, so a policy asks as it
    decides): for each option vector under the sub-goal vector `goal`, the k judgments of options most like it
    under goals most like it, best first. Never raises: a store that cannot answer gives none."""

    def near(self, goal: np.ndarray, options: np.ndarray, k: int) -> list[list[LessonHit]]: ...


class StopJudge(Protocol):
    """The model of the stop-state judgments (app/core/stopping.py) a session may learn from, fitted when there
    are at least `min_rows` of them. Never raises: a store that cannot answer gives none."""

    def model(self, min_rows: int) -> StopModel | None: ...


@dataclass(frozen=True)
class LessonContext:
    """Lessons retrieved for this instruction: `move[i]` for its i-th sub-instruction (best first), `stop` for
    its final target; `options` finds option judgments and `stop_states` the model of the stop-state judgments
    (None: the session uses no experience)."""

    move: list[list[LessonHit]] = field(default_factory=list)
    stop: list[LessonHit] = field(default_factory=list)
    options: OptionJudge | None = None
    stop_states: StopJudge | None = None

    def __bool__(self) -> bool:
        return bool(self.stop) or any(self.move)


@dataclass
class DecisionContext:
    """Everything a policy may read to decide step `step_index` (the map already holds this observation)."""

    step_index: int
    instruction: str
    landmarks: list[str]
    observation: Observation
    map: VerbalTopologicalMap
    experiences: list[tuple[Experience, float]]
    cot: bool = True
    max_steps: int = 15
    # JSON-serialisable state the policy keeps between steps (persisted by the caller).
    policy_state: dict[str, Any] = field(default_factory=dict)
    lessons: LessonContext = field(default_factory=LessonContext)


class StopAdvisor(Protocol):
    """Says, for another policy's prompt, what the model of the store's stop-state judgments makes of this
    place (None where it has nothing to say), and records the step's stop state so reflection can judge it."""

    def stop_advice(self, ctx: DecisionContext) -> str | None: ...


@runtime_checkable
class Policy(Protocol):
    """Chooses <T, P, A> for one step."""

    name: str

    async def decide(self, ctx: DecisionContext) -> Decision: ...
