"""The serialisable state of one episode, so the API can store it in SQL between steps."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, Field

from app.core.decision import Decision
from app.core.experience import Experience
from app.core.navgraph import NavigationGraph


class Exclusion(BaseModel):
    """Experience a session must not retrieve: everything learnt in `environment_id` or, with `path_id`, only
    what was learnt on that reference path there (or on an unrecorded one). How the benchmark's leakage-free
    protocols (other-scans, other-paths) are enforced by the server itself; a deployment may use it to test
    how experience from elsewhere transfers."""

    environment_id: str = Field(min_length=1, max_length=200)
    path_id: str | None = Field(default=None, min_length=1, max_length=200)

    def excludes(self, environment_id: str | None, path_id: str | None) -> bool:
        """Whether experience of this origin is excluded."""
        if environment_id != self.environment_id:
            return False
        return self.path_id is None or path_id is None or path_id == self.path_id


class AgentConfig(BaseModel):
    """Per-session switches (contract: `config`)."""

    policy: Literal["builtin", "llm"] = "builtin"
    shots: int = Field(default=2, ge=0, le=10)
    cot: bool = True
    reflection: bool = True
    max_steps: int = Field(default=15, ge=1, le=100)
    exclude: Exclusion | None = None
    # Places to walk on past the stop for learning (app/core/walking_on.py; at most MAX_BEYOND): a session on a
    # server-held task whose built-in policy stops asks its robot to (the step's `walk_on`, v1.x, additive).
    look_past_stop: int = Field(default=0, ge=0, le=8)


class Feedback(BaseModel):
    """A person's verdict on an episode, when there is no ground truth."""

    success: bool | None = None
    comment: str | None = Field(default=None, max_length=2000)


class RetrievedExperience(BaseModel):
    experience: Experience
    similarity: float


class CandidateRecord(BaseModel):
    """A candidate as it was offered at a step (for reflection)."""

    viewpoint_id: str
    direction: str
    text: str


class StepRecord(BaseModel):
    """What the agent saw and chose at one step."""

    step_index: int
    viewpoint_id: str
    description: str
    candidates: list[CandidateRecord]
    decision: Decision


class EpisodeState(BaseModel):
    """Everything the agent needs to continue, evaluate and reflect on an episode."""

    instruction: str
    config: AgentConfig = Field(default_factory=AgentConfig)
    landmarks: list[str] = Field(default_factory=list)
    experiences: list[RetrievedExperience] = Field(default_factory=list)
    map: dict[str, Any] = Field(default_factory=dict)
    steps: list[StepRecord] = Field(default_factory=list)
    policy_state: dict[str, Any] = Field(default_factory=dict)
    status: Literal["active", "stopped"] = "active"
    retrieval_ms: float = 0.0
    retrieval_note: str | None = None

    def trajectory(self) -> list[str]:
        """Viewpoints visited in order, including the final one reached by the last move."""
        traj = [s.viewpoint_id for s in self.steps]
        if self.steps and self.steps[-1].decision.action.type == "move":
            traj.append(str(self.steps[-1].decision.action.viewpoint_id))
        return traj


@dataclass(frozen=True)
class ReflectionInput:
    """What reflection knows of a finished episode: the episode, where it ran, and how it ended (the reference
    path on the environment's graph, metrics, or a person's feedback; any of them may be missing)."""

    state: EpisodeState
    session_id: str
    environment_id: str | None = None
    graph: NavigationGraph | None = None
    reference_path: list[str] | None = None
    metrics: Mapping[str, float] | None = None
    feedback: Feedback | None = None
    # The reference path's id where the robot named one (session metadata `path_id`): lets the leakage-free
    # protocols tell experience of the same path from experience of other paths.
    path_id: str | None = None
    # The graph and reference path are the server's (a task an admin registered, or the simulator's own),
    # not what a robot sent: only then is the outcome `server_scored` (app/core/admission.py).
    server_truth: bool = False

    @property
    def scored(self) -> bool:
        """The reference path is known on the graph: every step can be judged, not only the outcome."""
        return self.graph is not None and bool(self.reference_path)
