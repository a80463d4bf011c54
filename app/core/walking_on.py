"""Walking on past the stop, for learning: after an episode stops, a built-in policy that never stops walks on a
few places and records its stop state at each, so that reflection judges them too (here, and the place it went
on to). The episode's trajectory and metrics stay those of its stop. The simulator walks on itself
(`EpisodeRunner(look_past_stop=…)`); a robot on a server-held task is asked to (`config.look_past_stop`, the
contract's `walk_on`), step by step through the same functions, so both fill a store alike."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any

from pydantic import BaseModel, Field

from app.core.agent import NavigationAgent, StepResult
from app.core.builtin_policy import BuiltinPolicy
from app.core.episode import EpisodeState
from app.core.observation import Observation
from app.core.stopping import BEYOND_POLICY_KEY, STATE_POLICY_KEY

StepFn = Callable[[EpisodeState, Observation, int], Awaitable[StepResult]]


class PastStopWalk(BaseModel):
    """A walk past the stop in progress (JSON, so a service keeps it between a robot's requests)."""

    state: EpisodeState  # the walking policy's episode state after its latest step
    stop_index: int  # the step at which the episode stopped
    last_index: int  # the last step index at which a place is recorded
    next_index: int  # the step index of the place the walk asks for next
    viewpoint_id: str | None  # where it asks to go next; None once the walk is over
    beyond: dict[str, dict[str, Any]] = Field(default_factory=dict)  # BEYOND_POLICY_KEY's value
    answers: dict[str, Any] = Field(
        default_factory=dict
    )  # what a service answered for each place, for replays

    @property
    def places_left(self) -> int:
        """Places still to walk to, counting the one asked for now (0 once the walk is over)."""
        return self.last_index - self.next_index + 1 if self.viewpoint_id is not None else 0

    @property
    def place(self) -> int:
        """The number, past the stop, of the place asked for now (1 for the first)."""
        return self.next_index - self.stop_index


def walking_agent(agent: NavigationAgent) -> NavigationAgent | None:
    """`agent` with a built-in policy that walks on (BuiltinParams.walk_on), sharing its retriever and
    everything else; None where the agent's built-in policy is some other kind (nothing to walk on with)."""
    policy = agent.policies.get("builtin")
    if not isinstance(policy, BuiltinPolicy):
        return None
    walking = BuiltinPolicy(policy.embedder, replace(policy.params, walk_on=True))
    return NavigationAgent(
        retriever=agent.retriever,
        policies={**agent.policies, "builtin": walking},
        landmarks=agent.landmarks,
        corrector=agent.corrector,
        describer=agent.describer,
    )


async def begin_walk(
    step: StepFn,
    before: EpisodeState,
    observation: Observation,
    stop_index: int,
    *,
    places: int,
    max_steps: int,
) -> PastStopWalk | None:
    """Decide again, with the walking policy, the step at which the episode stopped (from the state before it):
    the place it would have moved to is the first one past the stop. None when there is nowhere to walk (no
    steps left, or the walking policy has no option either)."""
    last = min(stop_index + places, max_steps - 1)
    if last <= stop_index:
        return None
    result = await step(before, observation, stop_index)
    action = result.decision.action
    if action.type != "move" or action.viewpoint_id is None:
        return None
    return PastStopWalk(
        state=result.state,
        stop_index=stop_index,
        last_index=last,
        next_index=stop_index + 1,
        viewpoint_id=str(action.viewpoint_id),
    )


async def walk_on(step: StepFn, walk: PastStopWalk, observation: Observation) -> PastStopWalk:
    """One place past the stop (`observation` is taken there): record the walking policy's stop state and where
    it goes on to; ask for that place next unless this was the last one."""
    index = walk.next_index
    result = await step(walk.state, observation, index)
    action = result.decision.action
    if action.type != "move" or action.viewpoint_id is None:
        return walk.model_copy(update={"state": result.state, "next_index": index + 1, "viewpoint_id": None})
    recorded = result.state.policy_state.get(STATE_POLICY_KEY, {}).get(str(index))
    beyond = {
        **walk.beyond,
        str(index): {"state": recorded, "at": observation.viewpoint_id, "next": action.viewpoint_id},
    }
    return walk.model_copy(
        update={
            "state": result.state,
            "beyond": beyond,
            "next_index": index + 1,
            "viewpoint_id": str(action.viewpoint_id) if index < walk.last_index else None,
        }
    )


def with_beyond(state: EpisodeState, beyond: dict[str, dict[str, Any]] | None) -> EpisodeState:
    """The episode's state as reflection judges it: with the places walked past the stop, when there are any."""
    if not beyond:
        return state
    return state.model_copy(update={"policy_state": {**state.policy_state, BEYOND_POLICY_KEY: beyond}})
