"""NavigationAgent: start / step / evaluate / reflect over a SyntheticWorld house, with the real embedder."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from app.adapters.memory_index import InMemoryExperienceIndex
from app.adapters.memory_lessons import InMemoryLessonIndex
from app.core.agent import (
    EpisodeStopped,
    InvalidDecision,
    NavigationAgent,
    StepOutOfOrder,
)
from app.core.builtin_policy import BuiltinPolicy
from app.core.decision import Action, Decision
from app.core.episode import AgentConfig, EpisodeState, Exclusion, Feedback, ReflectionInput
from app.core.experience import experience_id
from app.core.instruction import split_instruction
from app.core.landmarks import LandmarkMatcher
from app.core.metrics import OutcomeEvaluator
from app.core.perception import candidate_lines, scene_description
from app.core.policy import DecisionContext
from app.core.retrieval import ExperienceRetriever
from app.core.topological_map import VerbalTopologicalMap
from app.sim.synthetic import SyntheticWorld
from app.sim.world import Episode
from tests import factories as make

INSTRUCTION = "Walk past the sofa and stop at the kitchen door."


class ScriptedPolicy:
    """A Policy that plays a fixed list of actions (a viewpoint id to move to, or None to stop)."""

    name = "scripted"

    def __init__(self, actions: Sequence[str | None]) -> None:
        self.actions = list(actions)
        self.contexts: list[DecisionContext] = []
        self.decisions_in_map: list[int] = []  # how many decisions the map held when asked

    async def decide(self, ctx: DecisionContext) -> Decision:
        self.contexts.append(ctx)
        self.decisions_in_map.append(len(ctx.map.decisions))
        target = self.actions[ctx.step_index] if ctx.step_index < len(self.actions) else None
        return make.decision(ctx.step_index, ctx.observation.viewpoint_id, target, llm_ms=1.5)


class FailingIndex(InMemoryExperienceIndex):
    def query(self, vector, k):  # noqa: ANN001, ANN202
        raise RuntimeError("index is down")


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(seed=0, houses=1)


@pytest.fixture(scope="module")
def episode(world: SyntheticWorld) -> Episode:
    ep = world.episodes("synthetic:test", limit=1)[0]
    assert ep.distance is not None and ep.distance > 3.0  # stopping at the start is a failure
    start = world.observe(ep.scan, ep.start, ep.heading)
    assert ep.path[1] in {c.viewpoint_id for c in start.candidates}  # the scripted routes follow the path
    return ep


@pytest.fixture(scope="module")
def builtin(embedder) -> BuiltinPolicy:
    return BuiltinPolicy(embedder)


def _agent(embedder, policy=None, index=None, **kw) -> NavigationAgent:
    return NavigationAgent(
        retriever=ExperienceRetriever(embedder, index if index is not None else InMemoryExperienceIndex()),
        policies={"builtin": policy if policy is not None else BuiltinPolicy(embedder)},
        **kw,
    )


async def _drive(
    agent: NavigationAgent, world: SyntheticWorld, episode: Episode, config: AgentConfig | None = None
) -> EpisodeState:
    """The runner's loop: observe, step, follow the move, until done."""
    config = config or AgentConfig()
    state = await agent.start(episode.instruction, config)
    here, heading = episode.start, episode.heading
    for index in range(config.max_steps):
        result = await agent.step(state, world.observe(episode.scan, here, heading), index)
        state = result.state
        if result.decision.action.type == "move":
            nxt = str(result.decision.action.viewpoint_id)
            heading = world.heading_after_move(episode.scan, here, nxt)
            here = nxt
        if result.done:
            break
    return state


# -- start ---------------------------------------------------------------------------------------------------


async def test_start_extracts_landmarks_and_retrieves(embedder) -> None:
    agent = _agent(embedder)
    near = make.experience("near", ["sofa", "kitchen", "door"], "Pass the sofa to the kitchen.")
    far = make.experience("far", ["garage", "car"], "Go to the garage.")
    agent.retriever.add([far, near])
    state = await agent.start(INSTRUCTION, AgentConfig(shots=2))
    assert state.instruction == INSTRUCTION
    assert state.landmarks == ["sofa", "kitchen", "door"] == LandmarkMatcher().extract(INSTRUCTION)
    assert [r.experience.id for r in state.experiences] == ["near", "far"]
    assert state.experiences[0].similarity == pytest.approx(1.0, abs=1e-4)
    assert state.experiences[1].similarity < state.experiences[0].similarity
    assert state.status == "active" and state.steps == [] and state.retrieval_note is None
    assert state.map == VerbalTopologicalMap().to_json()
    one = await agent.start(INSTRUCTION, AgentConfig(shots=1))
    assert [r.experience.id for r in one.experiences] == ["near"]
    zero = await agent.start(INSTRUCTION, AgentConfig(shots=0))
    assert zero.experiences == []


async def test_start_default_config(embedder) -> None:
    state = await _agent(embedder).start(INSTRUCTION)
    assert state.config == AgentConfig()
    assert state.config.policy == "builtin" and state.config.shots == 2 and state.config.max_steps == 15


async def test_start_uses_llm_landmarks_and_falls_back_to_the_matcher(embedder) -> None:
    class FakeLandmarkLLM:
        def __init__(self, answer: list[str]) -> None:
            self.answer = answer

        async def extract(self, instruction: str) -> list[str]:
            return self.answer

    state = await _agent(embedder, landmark_llm=FakeLandmarkLLM(["piano"])).start(INSTRUCTION)
    assert state.landmarks == ["piano"]
    state = await _agent(embedder, landmark_llm=FakeLandmarkLLM([])).start(INSTRUCTION)
    assert state.landmarks == ["sofa", "kitchen", "door"]


async def test_failing_index_degrades_to_zero_shot(embedder) -> None:
    agent = _agent(embedder, index=FailingIndex())
    state = await agent.start(INSTRUCTION)
    assert state.experiences == []
    assert state.retrieval_note is not None
    assert "RuntimeError" in state.retrieval_note and "index is down" in state.retrieval_note
    assert "zero-shot" in state.retrieval_note
    assert state.landmarks == ["sofa", "kitchen", "door"]


@pytest.mark.parametrize("instruction", ["", "   ", "\n\t"])
async def test_empty_instruction_is_rejected(embedder, instruction: str) -> None:
    with pytest.raises(ValueError, match="empty"):
        await _agent(embedder).start(instruction)


def test_agent_config_bounds() -> None:
    for bad in ({"shots": 11}, {"shots": -1}, {"max_steps": 0}, {"max_steps": 101}, {"policy": "gpt"}):
        with pytest.raises(ValueError):
            AgentConfig(**bad)
    assert AgentConfig(shots=10, max_steps=100).shots == 10


async def test_unknown_policy_is_rejected(embedder) -> None:
    with pytest.raises(ValueError, match="llm"):
        await _agent(embedder).start(INSTRUCTION, AgentConfig(policy="llm"))


# -- step ----------------------------------------------------------------------------------------------------


async def test_step_writes_the_decision_into_the_map(embedder, world, episode, builtin) -> None:
    agent = _agent(embedder, builtin)
    state = await agent.start(episode.instruction)
    obs = world.observe(episode.scan, episode.start, episode.heading)
    result = await agent.step(state, obs, 0)
    dec = result.decision
    vmap = VerbalTopologicalMap.from_json(result.state.map)
    assert vmap.decisions == [dec]
    assert vmap.trajectory == [episode.start]
    assert vmap.is_visited(episode.start)
    assert vmap.description(episode.start) == scene_description(obs)
    assert set(vmap.frontier()) == {c.viewpoint_id for c in obs.candidates}
    assert dec.action.type == "move" and obs.candidate(str(dec.action.viewpoint_id)) is not None
    (record,) = result.state.steps
    assert record.step_index == 0 and record.viewpoint_id == episode.start
    assert record.decision == dec
    assert record.description == scene_description(obs)
    assert [(c.viewpoint_id, c.direction, c.text) for c in record.candidates] == [
        (ln.viewpoint_id, ln.direction, ln.text) for ln in candidate_lines(obs)
    ]
    assert result.done is False and result.state.status == "active"
    assert result.state.policy_state.get("sub_index") == 0
    assert result.timing.retrieval_ms == state.retrieval_ms  # the first step reports the retrieval


async def test_step_does_not_mutate_the_state_passed_in(embedder, world, episode, builtin) -> None:
    agent = _agent(embedder, builtin)
    state = await agent.start(episode.instruction)
    before = state.model_dump()
    obs = world.observe(episode.scan, episode.start, episode.heading)
    first = await agent.step(state, obs, 0)
    assert state.model_dump() == before
    assert first.state is not state
    # stepping from the same old state again is a pure function of it
    again = await agent.step(state, obs, 0)
    assert again.decision == first.decision
    assert again.state.steps == first.state.steps
    mid = first.state.model_dump()
    nxt = str(first.decision.action.viewpoint_id)
    heading = world.heading_after_move(episode.scan, episode.start, nxt)
    second = await agent.step(first.state, world.observe(episode.scan, nxt, heading), 1)
    assert first.state.model_dump() == mid
    assert len(second.state.steps) == 2
    assert second.timing.retrieval_ms == 0.0


async def test_step_index_out_of_order(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([episode.path[1]]))
    state = await agent.start(episode.instruction)
    obs = world.observe(episode.scan, episode.start, episode.heading)
    with pytest.raises(StepOutOfOrder):
        await agent.step(state, obs, 1)
    assert issubclass(StepOutOfOrder, ValueError)
    result = await agent.step(state, obs)  # no index: the next one is implied
    assert result.state.steps[0].step_index == 0
    with pytest.raises(StepOutOfOrder):
        await agent.step(result.state, obs, 0)  # re-sending an index is the API's business, not the agent's
    with pytest.raises(StepOutOfOrder):
        await agent.step(result.state, obs, 5)


async def test_step_after_stop_raises(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await agent.start(episode.instruction)
    obs = world.observe(episode.scan, episode.start, episode.heading)
    result = await agent.step(state, obs, 0)
    assert result.done is True and result.state.status == "stopped"
    assert result.decision.action == Action.stop()
    assert result.timing.llm_ms == 1.5  # the policy's own LLM time is passed through
    assert result.state.trajectory() == [episode.start]
    with pytest.raises(EpisodeStopped):
        await agent.step(result.state, obs, 1)


async def test_max_steps_forces_done(embedder, world, episode) -> None:
    path = episode.path
    agent = _agent(embedder, ScriptedPolicy(path[1:]))
    state = await _drive(agent, world, episode, AgentConfig(max_steps=2))
    assert len(state.steps) == 2
    assert state.status == "stopped"
    assert state.steps[-1].decision.action == Action.move(path[2])  # done although the action was a move
    assert state.trajectory() == path[:3]
    with pytest.raises(EpisodeStopped):
        await agent.step(state, world.observe(episode.scan, path[2], 0.0), 2)


async def test_max_steps_one(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy(episode.path[1:]))
    state = await agent.start(episode.instruction, AgentConfig(max_steps=1))
    result = await agent.step(state, world.observe(episode.scan, episode.start, episode.heading), 0)
    assert result.done and result.state.status == "stopped"


async def test_move_to_an_unlisted_candidate_is_invalid(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy(["not-a-neighbour"]))
    state = await agent.start(episode.instruction)
    before = state.model_dump()
    with pytest.raises(InvalidDecision, match="not-a-neighbour"):
        await agent.step(state, world.observe(episode.scan, episode.start, episode.heading), 0)
    assert state.model_dump() == before


async def test_policy_sees_the_context(embedder, world, episode) -> None:
    policy = ScriptedPolicy([episode.path[1]])
    agent = _agent(embedder, policy)
    agent.retriever.add([make.experience("e1", ["sofa"], "Go to the sofa.")])
    state = await agent.start(episode.instruction, AgentConfig(cot=False, max_steps=7))
    obs = world.observe(episode.scan, episode.start, episode.heading)
    await agent.step(state, obs, 0)
    (ctx,) = policy.contexts
    assert ctx.step_index == 0 and ctx.instruction == episode.instruction
    assert ctx.landmarks == state.landmarks
    assert ctx.observation == obs
    assert ctx.cot is False and ctx.max_steps == 7
    assert [e.id for e, _ in ctx.experiences] == ["e1"]
    assert ctx.map.trajectory == [episode.start]  # the map already holds this observation
    assert policy.decisions_in_map == [0]


async def test_builtin_decisions_explain_themselves_with_the_sub_instruction(
    embedder, world, episode, builtin
) -> None:
    state = await _drive(_agent(embedder, builtin), world, episode)
    subs = [s.text for s in split_instruction(episode.instruction)]
    assert state.steps
    for step in state.steps:
        dec = step.decision
        assert dec.thinking.strip() and dec.planning.strip()
        assert any(s in dec.thinking for s in subs), dec.thinking
        assert any(s in dec.planning for s in subs), dec.planning
    assert f"'{subs[0]}'" in state.steps[0].decision.thinking


async def test_same_episode_twice_gives_the_same_trajectory(embedder, world, episode) -> None:
    a = await _drive(_agent(embedder), world, episode)
    b = await _drive(_agent(embedder), world, episode)
    assert a.trajectory() == b.trajectory()
    assert [s.decision.action for s in a.steps] == [s.decision.action for s in b.steps]
    assert [s.decision.thinking for s in a.steps] == [s.decision.thinking for s in b.steps]
    traj = a.trajectory()
    assert traj[0] == episode.start
    graph = world.graph(episode.scan)
    assert all(b in graph.neighbours(a) for a, b in zip(traj, traj[1:], strict=False))


# -- evaluate ------------------------------------------------------------------------------------------------


async def test_evaluate_reference_trajectory_is_a_success(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy(episode.path[1:] + [None]))
    state = await _drive(agent, world, episode)
    assert state.trajectory() == episode.path
    graph = world.graph(episode.scan)
    m = NavigationAgent.evaluate(state, graph, episode.path)
    assert m["sr"] == 1.0 and m["osr"] == 1.0
    assert m["ne"] == 0.0
    assert m["spl"] == pytest.approx(1.0)
    assert m["ndtw"] == pytest.approx(1.0) and m["sdtw"] == pytest.approx(1.0)
    assert m["tl"] == pytest.approx(graph.distance(episode.start, episode.goal))
    assert m == OutcomeEvaluator(graph).evaluate(episode.path, episode.path).as_dict()


async def test_evaluate_stopping_at_start_is_a_failure(embedder, world, episode) -> None:
    state = await _drive(_agent(embedder, ScriptedPolicy([None])), world, episode)
    m = NavigationAgent.evaluate(state, world.graph(episode.scan), episode.path)
    assert m["sr"] == 0.0 and m["spl"] == 0.0 and m["tl"] == 0.0
    assert m["ne"] == pytest.approx(world.graph(episode.scan).distance(episode.start, episode.goal))


# -- reflect -------------------------------------------------------------------------------------------------


async def test_reflect_on_a_failed_episode(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await _drive(agent, world, episode)
    graph = world.graph(episode.scan)
    exp = await agent.reflect(
        ReflectionInput(
            state, session_id="sess-1", environment_id=episode.scan, graph=graph, reference_path=episode.path
        )
    )
    assert exp is not None
    assert exp.id == experience_id("sess-1", None)
    assert exp.source_session_id == "sess-1" and exp.environment_id == episode.scan
    assert exp.landmarks == state.landmarks and exp.instruction == episode.instruction
    assert exp.metadata["reflection"] == "ground_truth"
    assert exp.outcome == NavigationAgent.evaluate(state, graph, episode.path)
    assert exp.outcome["sr"] == 0.0
    rev = exp.revised
    assert rev is not None and rev.step_index == 0
    assert rev.action.type == "move"
    best = min(graph.neighbours(episode.start), key=lambda n: (graph.distance(n, episode.goal), n))
    assert rev.action.viewpoint_id == best
    assert graph.distance(best, episode.goal) < graph.distance(episode.start, episode.goal)
    assert "stopped" in rev.reason
    assert [s.viewpoint_id for s in exp.scenes] == [episode.start]
    assert exp.scenes[0].description == state.steps[0].description
    # same session -> same id (a re-run reflection job upserts)
    again = await agent.reflect(
        ReflectionInput(state, session_id="sess-1", graph=graph, reference_path=episode.path)
    )
    assert again is not None and again.id == exp.id and again.revised == exp.revised


async def test_reflect_on_a_wrong_turn_finds_the_first_mistake(embedder, world, episode) -> None:
    graph = world.graph(episode.scan)
    path = episode.path
    # follow the route one step, then turn off it to a neighbour that is farther from the goal
    off = max(graph.neighbours(path[1]), key=lambda n: (graph.distance(n, episode.goal), n))
    assert graph.distance(off, episode.goal) > graph.distance(path[1], episode.goal)
    agent = _agent(embedder, ScriptedPolicy([path[1], off, None]))
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(ReflectionInput(state, session_id="s", graph=graph, reference_path=path))
    assert exp is not None and exp.revised is not None
    assert exp.revised.step_index == 1
    assert "moved away" in exp.revised.reason
    wrong = next(c for c in state.steps[1].candidates if c.viewpoint_id == off)
    assert exp.revised.wrong_text == wrong.text


async def test_reflect_on_a_successful_episode_has_no_revision(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy(episode.path[1:] + [None]))
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(
        ReflectionInput(state, session_id="ok", graph=world.graph(episode.scan), reference_path=episode.path)
    )
    assert exp is not None and exp.revised is None and exp.outcome["sr"] == 1.0
    assert len(exp.decisions) == len(episode.path)
    assert [d.chosen_text for d in exp.decisions][-1] == ""  # the stop chose nothing


async def test_reflect_returns_none_when_reflection_is_off(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await _drive(agent, world, episode, AgentConfig(reflection=False))
    exp = await agent.reflect(
        ReflectionInput(
            state,
            session_id="s",
            graph=world.graph(episode.scan),
            reference_path=episode.path,
            feedback=Feedback(success=False),
        )
    )
    assert exp is None


async def test_reflect_without_steps_returns_none(embedder) -> None:
    agent = _agent(embedder)
    state = await agent.start(INSTRUCTION)
    assert (
        await agent.reflect(ReflectionInput(state, session_id="s", feedback=Feedback(success=False))) is None
    )


async def test_reflect_with_only_feedback_uses_the_feedback_path(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(
        ReflectionInput(
            state, session_id="fb", feedback=Feedback(success=False, comment="stopped one room short")
        )
    )
    assert exp is not None
    assert exp.metadata["reflection"] == "feedback"
    assert exp.outcome == {"sr": 0.0}
    assert exp.id == experience_id("fb", None)
    rev = exp.revised
    assert rev is not None and rev.step_index == 0 and rev.action.type == "move"
    listed = {c.viewpoint_id: c for c in state.steps[0].candidates}
    assert rev.action.viewpoint_id in listed
    assert rev.correct_text == listed[str(rev.action.viewpoint_id)].text
    assert "stopped one room short" in rev.reason
    ok = await agent.reflect(ReflectionInput(state, session_id="fb2", feedback=Feedback(success=True)))
    assert ok is not None and ok.revised is None and ok.outcome == {"sr": 1.0}


async def test_reflect_with_only_metrics_keeps_the_episode_without_revision(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(ReflectionInput(state, session_id="m", metrics={"sr": 0.0, "ne": 9.5}))
    assert exp is not None and exp.revised is None
    assert exp.metadata["reflection"] == "metrics_only"
    assert exp.outcome == {"sr": 0.0, "ne": 9.5}
    assert await agent.reflect(ReflectionInput(state, session_id="none")) is None


async def test_reflected_experience_is_retrievable_for_the_next_episode(embedder, world, episode) -> None:
    agent = _agent(embedder, ScriptedPolicy([None]))
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(
        ReflectionInput(state, session_id="s", graph=world.graph(episode.scan), reference_path=episode.path)
    )
    assert exp is not None
    agent.retriever.add([exp])
    nxt = await agent.start(episode.instruction)
    assert [r.experience.id for r in nxt.experiences] == [exp.id]
    assert nxt.experiences[0].experience.revised == exp.revised
    vec = agent.retriever.query_vector(nxt.landmarks, episode.instruction)
    key = agent.retriever.vectors([exp])[0]
    assert nxt.experiences[0].similarity == pytest.approx(float(np.dot(vec, key)), abs=1e-5)
    assert nxt.experiences[0].similarity == pytest.approx(1.0, abs=1e-4)  # same landmarks, same key text


async def test_reflection_judges_every_step_into_lessons_that_the_next_episodes_receive(
    embedder, world, episode
) -> None:
    lessons_index = InMemoryLessonIndex(embedder.dimension)
    retriever = ExperienceRetriever(embedder, InMemoryExperienceIndex(), lessons_index)
    policy = ScriptedPolicy([episode.path[1], None])  # one right move, then a stop far from the goal
    agent = NavigationAgent(retriever=retriever, policies={"builtin": policy})
    state = await _drive(agent, world, episode)
    exp = await agent.reflect(
        ReflectionInput(
            state,
            session_id="s-lessons",
            environment_id=episode.scan,
            graph=world.graph(episode.scan),
            reference_path=episode.path,
            path_id="p1",
        )
    )
    assert exp is not None and exp.metadata["path_id"] == "p1"
    kinds = [(lesson.kind, lesson.step_index, lesson.mistaken) for lesson in exp.lessons]
    assert ("move", 0, False) in kinds and ("move", 1, True) in kinds and ("stop", 1, True) in kinds
    # both places stood at lie on the reference path: every option listed there is judged, one the way each
    judged = [lesson for lesson in exp.lessons if lesson.kind == "option"]
    assert {lesson.step_index for lesson in judged} == {0, 1}
    assert [lesson.verdict for lesson in judged].count("the_way") == 2
    retriever.add([exp])
    assert lessons_index.count() == len(exp.lessons)
    await _drive(agent, world, episode)
    seen = policy.contexts[-1].lessons
    assert any(h.experience_id == exp.id for hits in seen.move for h in hits) and seen.stop
    first = policy.contexts[0]
    start = first.observation.candidates
    goal = embedder.embed([first.instruction])[0]
    assert seen.options is not None
    found = seen.options.near(goal, embedder.embed([c.text or "-" for c in start]), 4)
    assert all(h.experience_id == exp.id for hits in found for h in hits) and any(found)
    excluded = AgentConfig(exclude=Exclusion(environment_id=episode.scan))
    await _drive(agent, world, episode, config=excluded)
    hidden = policy.contexts[-1].lessons
    assert not hidden  # the session's exclusion holds for lessons too
    assert hidden.options is not None and not any(hidden.options.near(goal, embedder.embed(["a door"]), 4))
