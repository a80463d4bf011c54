"""ExperienceCorrector.with_llm (S_ref) with a scripted stand-in for a hosted LLM, and the agent's fallbacks."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import pytest

from app.adapters.memory_index import InMemoryExperienceIndex
from app.core.agent import NavigationAgent
from app.core.builtin_policy import BuiltinPolicy
from app.core.corrector import ExperienceCorrector
from app.core.decision import Action, Decision
from app.core.episode import AgentConfig, EpisodeState, Feedback, ReflectionInput
from app.core.experience import experience_id
from app.core.policy import DecisionContext
from app.core.ports import LLMError, LLMTimeout
from app.core.prompts import S_REF
from app.core.retrieval import ExperienceRetriever
from app.core.topological_map import VerbalTopologicalMap
from app.sim.synthetic import SyntheticWorld
from app.sim.world import Episode
from tests import factories as make
from tests.scripted_llm import ScriptedLLM


class ScriptedPolicy:
    name = "scripted"

    def __init__(self, actions: Sequence[str | None]) -> None:
        self.actions = list(actions)

    async def decide(self, ctx: DecisionContext) -> Decision:
        target = self.actions[ctx.step_index] if ctx.step_index < len(self.actions) else None
        i = ctx.step_index
        return make.decision(
            i, ctx.observation.viewpoint_id, target, thinking=f"I think step {i}", planning=f"I plan step {i}"
        )


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(seed=0, houses=1)


@pytest.fixture(scope="module")
def episode(world: SyntheticWorld) -> Episode:
    return world.episodes("synthetic:test", limit=1)[0]


async def _played(
    embedder, world: SyntheticWorld, episode: Episode, actions, policy_key="llm"
) -> EpisodeState:
    """An episode played by a scripted policy registered under `policy_key` (its state, with a real map)."""
    agent = NavigationAgent(
        retriever=ExperienceRetriever(embedder, InMemoryExperienceIndex()),
        policies={policy_key: ScriptedPolicy(actions)},
    )
    state = await agent.start(episode.instruction, AgentConfig(policy=policy_key))
    here, heading = episode.start, episode.heading
    for i in range(state.config.max_steps):
        result = await agent.step(state, world.observe(episode.scan, here, heading), i)
        state = result.state
        if result.decision.action.type == "move":
            nxt = str(result.decision.action.viewpoint_id)
            heading = world.heading_after_move(episode.scan, here, nxt)
            here = nxt
        if result.done:
            break
    return state


@pytest.fixture
async def two_steps(embedder, world, episode) -> EpisodeState:
    """Moved one step along the route, then stopped far from the goal."""
    return await _played(embedder, world, episode, [episode.path[1], None])


METRICS = {"ne": 10.71, "sr": 0.0, "osr": 0.0, "spl": 0.0, "tl": 2.5, "ndtw": 0.31}


def _answer(step_index: int, action: str, **extra: Any) -> str:
    return json.dumps(
        {
            "step_index": step_index,
            "reason": extra.get("reason", "it stopped before reaching the living room"),
            "thinking": extra.get("thinking", "The stairs down are still ahead."),
            "planning": extra.get("planning", "Go down the stairs, then turn left."),
            "action": action,
        }
    )


async def test_valid_answer_gives_an_experience_with_the_revised_action(two_steps: EpisodeState) -> None:
    step = two_steps.steps[1]
    target = next(c for c in step.candidates if c.viewpoint_id not in two_steps.trajectory())
    llm = ScriptedLLM([_answer(1, target.viewpoint_id)])
    exp = await ExperienceCorrector(llm).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="sess-llm", environment_id="synth-000"
    )
    assert exp is not None
    assert exp.id == experience_id("sess-llm", None)
    assert exp.metadata["reflection"] == "llm"
    assert exp.outcome == METRICS
    assert exp.environment_id == "synth-000" and exp.source_session_id == "sess-llm"
    rev = exp.revised
    assert rev is not None
    assert rev.step_index == 1
    assert rev.action == Action.move(target.viewpoint_id)
    assert rev.correct_text == target.text and rev.correct_direction == target.direction
    assert rev.wrong_text == ""  # the original decision at step 1 was a stop
    assert rev.reason == "it stopped before reaching the living room"
    assert rev.thinking == "The stairs down are still ahead."
    assert rev.planning == "Go down the stairs, then turn left."
    assert len(exp.decisions) == 2 and len(exp.scenes) == 2
    assert len(llm.calls) == 1


async def test_answer_in_prose_and_fences_is_still_parsed(two_steps: EpisodeState) -> None:
    wrapped = "Sure! Here is my review:\n```json\n" + _answer(0, "STOP") + "\n```\nHope it helps."
    exp = await ExperienceCorrector(ScriptedLLM([wrapped])).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    assert exp is not None and exp.revised is not None
    assert exp.revised.step_index == 0 and exp.revised.action == Action.stop()
    step0 = two_steps.steps[0]
    chosen = next(c for c in step0.candidates if c.viewpoint_id == step0.decision.action.viewpoint_id)
    assert exp.revised.wrong_text == chosen.text
    assert exp.revised.correct_text == ""


async def test_the_prompt_holds_instruction_map_decisions_and_metrics(two_steps: EpisodeState) -> None:
    llm = ScriptedLLM([_answer(1, "stop")])
    await ExperienceCorrector(llm, max_tokens=333).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    (call,) = llm.calls
    system, user = call["messages"]
    assert system.role == "system" and system.text == S_REF
    assert user.role == "user"
    text = user.text
    assert two_steps.instruction in text
    map_text = VerbalTopologicalMap.from_json(two_steps.map).encode()
    assert map_text.startswith("Trajectory:")
    assert map_text in text
    for key in ("ne=10.71", "sr=0.00", "osr=0.00", "spl=0.00", "tl=2.50", "ndtw=0.31"):
        assert key in text
    assert "the robot did not stop at the goal" in text
    assert "I think step 0" in text and "I plan step 1" in text
    assert f"action: {two_steps.steps[0].decision.action.viewpoint_id}" in text
    assert "action: stop" in text
    assert call["max_tokens"] == 333
    schema = call["schema"]
    assert schema["properties"]["step_index"]["maximum"] == 1
    enum = schema["properties"]["action"]["enum"]
    assert enum[0] == "stop"
    assert set(enum[1:]) == {c.viewpoint_id for s in two_steps.steps for c in s.candidates}


async def test_feedback_goes_into_the_prompt_and_the_outcome(two_steps: EpisodeState) -> None:
    llm = ScriptedLLM([_answer(1, "stop")])
    exp = await ExperienceCorrector(llm).with_llm(
        two_steps,
        metrics=None,
        feedback=Feedback(success=False, comment="one room short"),
        session_id="s",
        environment_id=None,
    )
    assert exp is not None and exp.outcome == {"sr": 0.0}
    text = llm.calls[0]["messages"][1].text
    assert "a person says it failed" in text and 'comment: "one room short"' in text


async def test_no_evaluation_at_all_is_said_so(two_steps: EpisodeState) -> None:
    llm = ScriptedLLM([_answer(1, "stop")])
    exp = await ExperienceCorrector(llm).with_llm(
        two_steps, metrics=None, feedback=None, session_id="s", environment_id=None
    )
    assert exp is not None and exp.outcome is None
    assert "no evaluation is available" in llm.calls[0]["messages"][1].text


@pytest.mark.parametrize(
    "answer",
    [
        pytest.param(_answer(1, "vp-does-not-exist"), id="unknown-viewpoint"),
        pytest.param(_answer(7, "stop"), id="step-out-of-range"),
        pytest.param("I think the second step was wrong.", id="no-json"),
        pytest.param("", id="empty"),
        pytest.param(json.dumps({"step_index": 1, "reason": "r"}), id="no-action"),
        pytest.param(json.dumps({"action": "stop"}), id="no-step-index"),
        pytest.param(json.dumps({"step_index": "second", "action": "stop"}), id="step-index-not-a-number"),
        pytest.param("[1, 2, 3]", id="json-array"),
    ],
)
async def test_nonsense_answers_give_none(two_steps: EpisodeState, answer: str) -> None:
    exp = await ExperienceCorrector(ScriptedLLM([answer])).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    assert exp is None


async def test_viewpoint_listed_at_another_step_only_is_rejected(two_steps: EpisodeState) -> None:
    at0 = {c.viewpoint_id for c in two_steps.steps[0].candidates}
    at1 = {c.viewpoint_id for c in two_steps.steps[1].candidates}
    only0 = sorted(at0 - at1)
    assert only0, "the fixture needs a viewpoint offered at step 0 but not at step 1"
    exp = await ExperienceCorrector(ScriptedLLM([_answer(1, only0[0])])).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    assert exp is None


@pytest.mark.parametrize("index", [-1, -2])
async def test_negative_step_index_is_rejected(two_steps: EpisodeState, index: int) -> None:
    # regression: state.steps[-1] used to accept -1 as "the last step"
    exp = await ExperienceCorrector(ScriptedLLM([_answer(index, "stop")])).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    assert exp is None


@pytest.mark.parametrize("error", [LLMTimeout("took too long"), LLMError("HTTP 500")])
async def test_llm_errors_give_none(two_steps: EpisodeState, error: Exception) -> None:
    llm = ScriptedLLM([error])
    exp = await ExperienceCorrector(llm).with_llm(
        two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
    )
    assert exp is None
    assert len(llm.calls) == 1


async def test_without_llm_or_steps_gives_none(two_steps: EpisodeState) -> None:
    assert (
        await ExperienceCorrector().with_llm(
            two_steps, metrics=METRICS, feedback=None, session_id="s", environment_id=None
        )
        is None
    )
    llm = ScriptedLLM([])
    empty = make.episode_state("Go to the kitchen.", config=AgentConfig(policy="llm"))
    assert (
        await ExperienceCorrector(llm).with_llm(
            empty, metrics=METRICS, feedback=None, session_id="s", environment_id=None
        )
        is None
    )
    assert llm.calls == []


# -- the agent's reflection paths -------------------------------------------------------------------------------


def _llm_agent(embedder, llm: ScriptedLLM) -> NavigationAgent:
    builtin = BuiltinPolicy(embedder)
    return NavigationAgent(
        retriever=ExperienceRetriever(embedder, InMemoryExperienceIndex()),
        policies={"builtin": builtin, "llm": builtin},
        corrector=ExperienceCorrector(llm),
    )


async def test_agent_reflect_llm_garbage_falls_back_to_ground_truth(
    embedder, world, episode, two_steps
) -> None:
    llm = ScriptedLLM(["no idea, sorry"])
    agent = _llm_agent(embedder, llm)
    graph = world.graph(episode.scan)
    exp = await agent.reflect(
        ReflectionInput(two_steps, session_id="s-gt", graph=graph, reference_path=episode.path)
    )
    assert len(llm.calls) == 1  # the LLM was asked first
    assert exp is not None
    assert exp.metadata["reflection"] == "ground_truth"
    assert exp.id == experience_id("s-gt", None)
    assert exp.outcome == NavigationAgent.evaluate(two_steps, graph, episode.path)
    rev = exp.revised
    assert rev is not None and rev.step_index == 1  # the stop far from the goal
    best = min(graph.neighbours(episode.path[1]), key=lambda n: (graph.distance(n, episode.goal), n))
    assert rev.action == Action.move(best)


async def test_agent_reflect_llm_timeout_falls_back_to_feedback(embedder, two_steps) -> None:
    llm = ScriptedLLM([LLMTimeout("slow")])
    exp = await _llm_agent(embedder, llm).reflect(
        ReflectionInput(two_steps, session_id="s-fb", feedback=Feedback(success=False, comment="wrong room"))
    )
    assert len(llm.calls) == 1
    assert exp is not None and exp.metadata["reflection"] == "feedback"
    assert exp.revised is not None and "wrong room" in exp.revised.reason


async def test_agent_reflect_uses_the_llm_answer_when_it_is_valid(
    embedder, world, episode, two_steps
) -> None:
    llm = ScriptedLLM([_answer(0, "stop", reason="the landing was the wrong way")])
    exp = await _llm_agent(embedder, llm).reflect(
        ReflectionInput(
            two_steps, session_id="s-llm", graph=world.graph(episode.scan), reference_path=episode.path
        )
    )
    assert exp is not None and exp.metadata["reflection"] == "llm"
    assert exp.revised is not None and exp.revised.step_index == 0 and exp.revised.action == Action.stop()
    assert exp.revised.reason == "the landing was the wrong way"
    assert exp.outcome is not None and exp.outcome["sr"] == 0.0  # metrics computed from the graph
    prompt = llm.calls[0]["messages"][1].text
    assert f"ne={exp.outcome['ne']:.2f}" in prompt


async def test_agent_reflect_builtin_policy_never_asks_the_llm(embedder, world, episode) -> None:
    state = await _played(embedder, world, episode, [episode.path[1], None], policy_key="builtin")
    llm = ScriptedLLM([])
    exp = await _llm_agent(embedder, llm).reflect(
        ReflectionInput(state, session_id="s", graph=world.graph(episode.scan), reference_path=episode.path)
    )
    assert llm.calls == []
    assert exp is not None and exp.metadata["reflection"] == "ground_truth"


async def test_reflection_reports_its_usage_even_when_the_answer_is_useless(
    embedder, world, episode, two_steps
) -> None:
    """The agent's usage listeners see the reflection call (counted at /metrics as call="reflect")."""
    seen: list[tuple[str, Any]] = []
    agent = _llm_agent(embedder, ScriptedLLM(["no idea, sorry"]))
    agent.usage_listeners.append(lambda call, usage: seen.append((call, usage)))
    await agent.reflect(
        ReflectionInput(
            two_steps, session_id="s-u", graph=world.graph(episode.scan), reference_path=episode.path
        )
    )
    assert [call for call, _ in seen] == ["reflect"]
    usage = seen[0][1]
    assert usage.calls == 1 and usage.prompt_tokens > 0 and usage.completion_tokens > 0
    spent: list[Any] = []
    await ExperienceCorrector(ScriptedLLM([LLMError("down")])).with_llm(
        two_steps,
        metrics=METRICS,
        feedback=None,
        session_id="s",
        environment_id=None,
        usage_sink=spent.append,
    )
    assert spent == []  # no answer, nothing known to count
