"""The built-in policy: offline, deterministic, no LLM; it explains each choice and uses retrieved experience.

Each candidate is scored by SBERT similarity between the current sub-instruction and what the robot sees in
that direction, by agreement of direction words with the candidate's relative heading and elevation, by
novelty, and by votes of retrieved corrected decisions that resemble the current situation. Progress through
the sub-instructions follows landmarks seen and the step count; the agent stops when the final target is in
view within the usual path length, or when the length budget is spent.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

import numpy as np

from app.core.decision import Action, Decision
from app.core.instruction import SubInstruction, split_instruction
from app.core.lessons import LOOK_PARTS
from app.core.perception import CandidateLine, candidate_lines, scene_description
from app.core.policy import DecisionContext, OptionJudge
from app.core.ports import Embedder, LessonHit
from app.core.stopping import NEXT_POLICY_KEY, STATE_POLICY_KEY, StopEstimate, stop_state


@dataclass(frozen=True)
class BuiltinParams:
    """Weights and thresholds; tuned on R2R train/val_seen only (`sevln bench run --no-reflection --param NAME=VALUE`)."""

    w_text: float = 1.0
    w_next: float = 0.35
    w_turn: float = 0.45
    w_forward: float = 0.25
    w_vertical: float = 0.5
    w_revisit: float = 1.2
    w_experience: float = 1.5
    min_moves: int = 3
    expected_moves: int = 5
    max_moves: int = 6
    stop_similarity: float = 0.45
    advance_similarity: float = 0.5
    scene_match: float = 0.8
    experience_stop: float = 0.5
    instruction_gate: float = 0.75
    # Lessons (app/core/lessons.py), from any path or building: how strongly a lesson about a sub-goal like the
    # current one votes for candidates that look like its right way and against those like its wrong one.
    w_lesson: float = 1.5
    lesson_shots: int = 48
    lesson_goal_power: float = 2.0
    lesson_text_floor: float = 0.5
    lesson_direction: float = 0.5
    lesson_wrong: float = 1.0
    # Option judgments: every listed option of places on reference paths, judged the way or not under the
    # sub-instruction due there; the k nearest by (goal, option) vote on a candidate by their verdicts, weighted
    # by trust and a softmax of their similarity (sharpness). Chosen teacher-forced on train/val_seen.
    w_option: float = 0.5
    option_shots: int = 64
    option_sharpness: float = 20.0
    option_floor: float = 0.5  # judgments less alike than this (mean of goal and option cosines) do not vote
    # Stop lessons: a place that looks like where a like-worded final target was (or was not) reached.
    w_lesson_stop: float = 0.0
    lesson_place_floor: float = 0.6
    # Stop-state judgments (app/core/stopping.py): where the store holds at least this many, the policy stops
    # where their model says this place is likelier the destination than the next one, and walks on otherwise;
    # never before this many moves. Chosen on r2r:train by building (docs/self-evolution.md).
    stop_model_min_rows: int = 4000
    stop_state_min_moves: int = 2
    # Never stop before the last allowed step: only for the simulator's look past a stop (app/sim/runner.py),
    # which walks on from where an episode stopped so that reflection can judge the places beyond it.
    walk_on: bool = False


# Where `stop_advice` keeps the distances of the options it saw, to add the chosen one's to the way walked.
ADVICE_DISTANCES_KEY = "advice_distances"


def _odds(learned: StopEstimate, moves: int) -> str:
    return (
        f"learnt from {learned.rows} judged past situations, after {moves} moves this place is "
        f"{100 * abs(learned.advantage):.0f} points {'more' if learned.stop else 'less'} likely the destination "
        "than the next one"
    )


def _number(value: object) -> float:
    """A float the policy kept in the session's policy state (0 where it kept none, or something else)."""
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else 0.0


def scene_key(description: str, limit: int = 300) -> str:
    """The part of D_t used to recognise a place: its first line (the overall description), clipped.

    Short keys keep embedding cheap (the full D_t runs to hundreds of tokens) and do not depend on the
    heading the agent arrived with, so the same place matches itself."""
    first = description.strip().split("\n", 1)[0]
    return first[:limit]


@dataclass(frozen=True)
class _Guide:
    """One past decision that applies here: what was done (or should have been), and how much to trust it."""

    action: str
    text: str
    direction: str
    wrong_text: str
    corrected: bool
    trust: float
    match: float


@dataclass(frozen=True)
class _View:
    """What one step looks at, embedded: sub-instructions, candidates, the scene, and how well each
    sub-instruction's target matches what is seen here."""

    subs: list[SubInstruction]
    lines: list[CandidateLine]
    sub_vecs: np.ndarray
    cand_vecs: np.ndarray
    scene_vec: np.ndarray
    here_sim: np.ndarray


@dataclass(frozen=True)
class _Progress:
    """Where the agent is in the instruction: moves made, the sub-instruction followed and when it began."""

    moves: int
    index: int
    started: int
    advanced: bool

    @property
    def first_of_sub(self) -> bool:
        return self.moves == self.started


@dataclass
class _Scored:
    line: CandidateLine
    score: float
    parts: dict[str, float] = field(default_factory=dict)


class BuiltinPolicy:
    """A Policy that needs only an embedder (all-MiniLM-L6-v2 by default)."""

    name = "builtin"

    def __init__(self, embedder: Embedder, params: BuiltinParams | None = None) -> None:
        self.embedder = embedder
        self.params = params or BuiltinParams()

    async def decide(self, ctx: DecisionContext) -> Decision:
        return await asyncio.to_thread(self.decide_sync, ctx)

    # ---------------------------------------------------------------------------------------------------
    def decide_sync(self, ctx: DecisionContext) -> Decision:
        """Look (embed what matters), work out which sub-instruction is being followed, score the candidates,
        let retrieved experience vote, then stop or move, explaining why."""
        view = self._look(ctx)
        progress = self._progress(ctx, view)
        sub = view.subs[progress.index]
        scored = [
            self._score(ctx, ln, view.cand_vecs[i], view.sub_vecs, progress.index, sub, progress.first_of_sub)
            for i, ln in enumerate(view.lines)
        ]
        notes: list[str] = []
        guides = self._guidance(ctx, view.scene_vec) if ctx.experiences else []
        stop_bias = self._apply_guidance(guides, scored, view.cand_vecs, notes)
        if ctx.lessons:
            self._lesson_votes(ctx, view, progress, scored, notes)
            stop_bias += self._lesson_stop(ctx, view, notes)
        if ctx.lessons.options is not None:
            self._option_votes(ctx.lessons.options, view, progress, scored, notes)
        final_sim = float(view.here_sim[-1])
        learned = self._stop_estimate(ctx, view, progress)
        stop_reason = self._stop_reason(
            progress.moves, progress.index, len(view.subs), final_sim, stop_bias, view.lines, ctx, learned
        )
        if self.params.walk_on and view.lines and ctx.step_index < ctx.max_steps - 1:
            stop_reason = None
        if learned is not None and stop_reason is None:
            notes.append("Walking on is the better bet: " + _odds(learned, progress.moves) + ".")
        scored.sort(key=lambda s: (-s.score, s.line.viewpoint_id))
        ctx.policy_state["sub_index"] = progress.index
        ctx.policy_state["sub_started"] = progress.started
        if stop_reason or not scored:
            if scored:  # where it would have gone on to: reflection judges that place too
                ctx.policy_state[NEXT_POLICY_KEY] = {str(ctx.step_index): scored[0].line.viewpoint_id}
            return self._stop(ctx, view, progress, stop_reason, final_sim, notes)
        return self._move(ctx, view, progress, scored, notes)

    def stop_advice(self, ctx: DecisionContext) -> str | None:
        """What the stop model makes of this place, as one sentence for the LLM decider's prompt (StopAdvisor),
        where the store holds enough judged stop states; None otherwise. Keeps, in the session's policy state,
        what `decide_sync` keeps for its own stops: the sub-instruction followed, the way walked, and this step's
        stop state, which reflection judges, so an LLM session writes stop-state judgments too."""
        view = self._look(ctx)
        progress = self._progress(ctx, view)
        state = ctx.policy_state
        last = ctx.map.decisions[-1].action if ctx.map.decisions else None
        offered = state.pop(ADVICE_DISTANCES_KEY, {})
        if last is not None and last.type == "move" and isinstance(offered, dict):
            state["walked"] = _number(state.get("walked")) + _number(offered.get(str(last.viewpoint_id)))
        state[ADVICE_DISTANCES_KEY] = {ln.viewpoint_id: float(ln.distance or 0.0) for ln in view.lines}
        state["sub_index"], state["sub_started"] = progress.index, progress.started
        learned = self._stop_estimate(ctx, view, progress)
        if learned is None:
            return None
        better = "stopping here" if learned.stop else "walking on"
        return f"The store's judged stops favour {better}: {_odds(learned, progress.moves)}."

    def _stop_estimate(self, ctx: DecisionContext, view: _View, progress: _Progress) -> StopEstimate | None:
        """Record this step's stop state in the session (reflection judges it), and, where the store holds
        enough judged states and the move count allows a stop, what their model says."""
        p = self.params
        state = self.stop_state_of(ctx, view, progress)
        ctx.policy_state.setdefault(STATE_POLICY_KEY, {})[str(ctx.step_index)] = state
        judge = ctx.lessons.stop_states
        if judge is None or p.stop_model_min_rows <= 0 or progress.moves < p.stop_state_min_moves:
            return None
        model = judge.model(p.stop_model_min_rows)
        return None if model is None else model.estimate(state)

    @staticmethod
    def stop_state_of(ctx: DecisionContext, view: _View, progress: _Progress) -> dict[str, float]:
        """What the policy knows here when it decides whether to stop (app/core/stopping.py STOP_FEATURES);
        keeps the most any place so far read like the final target in the session's policy state."""
        final_sim = float(view.here_sim[-1])
        prev_max = _number(ctx.policy_state.get("max_final"))
        ctx.policy_state["max_final"] = max(prev_max, final_sim)
        ahead = float((view.cand_vecs @ view.sub_vecs[-1]).max()) if len(view.lines) else 0.0
        return stop_state(
            moves=progress.moves,
            n_subs=len(view.subs),
            index=progress.index,
            final_sim=final_sim,
            prev_max_final=prev_max,
            ahead_final=ahead,
            instruction=ctx.instruction,
            walked=_number(ctx.policy_state.get("walked")),
            sub_sim=float(view.here_sim[progress.index]),
            n_cands=len(view.lines),
            visits=ctx.map.visits(ctx.observation.viewpoint_id),
        )

    def _look(self, ctx: DecisionContext) -> _View:
        """Embed the sub-instructions' targets, what is seen here, each candidate's text and the scene, at once."""
        subs = split_instruction(ctx.instruction)
        lines = candidate_lines(ctx.observation)
        here_texts = self._here_texts(ctx)
        scene = scene_key(scene_description(ctx.observation))
        texts = (
            [s.target_text for s in subs] + here_texts + [ln.text or ln.direction for ln in lines] + [scene]
        )
        vecs = self.embedder.embed(texts)
        scene_vec = vecs[-1]
        vecs = vecs[:-1]
        sub_vecs = vecs[: len(subs)]
        here_vecs = vecs[len(subs) : len(subs) + len(here_texts)]
        cand_vecs = vecs[len(subs) + len(here_texts) :]
        here_sim = (sub_vecs @ here_vecs.T).max(axis=1) if len(here_texts) else np.zeros(len(subs))
        return _View(subs, lines, sub_vecs, cand_vecs, scene_vec, here_sim)

    def _progress(self, ctx: DecisionContext, view: _View) -> _Progress:
        """Which sub-instruction is followed now: move on when its landmark is seen here, or when the moves we
        expect to spend on it are spent."""
        p = self.params
        state = ctx.policy_state
        moves = sum(1 for d in ctx.map.decisions if d.action.type == "move")
        idx = min(int(state.get("sub_index", 0)), len(view.subs) - 1)
        started = int(state.get("sub_started", 0))
        advanced = False
        if (
            idx < len(view.subs) - 1
            and moves > started
            and (
                view.here_sim[idx] >= p.advance_similarity
                or moves - started >= self._budget(len(view.subs), idx)
            )
        ):
            idx += 1
            started = moves
            advanced = True
        return _Progress(moves=moves, index=idx, started=started, advanced=advanced)

    def _stop(
        self,
        ctx: DecisionContext,
        view: _View,
        progress: _Progress,
        stop_reason: str | None,
        final_sim: float,
        notes: list[str],
    ) -> Decision:
        sub, subs = view.subs[progress.index], view.subs
        reason = stop_reason or "no navigable candidate is listed"
        thinking = (
            f"I have made {progress.moves} moves and I am on '{sub.text}'. {reason}. "
            f"The final target '{subs[-1].target_text}' matches this place with similarity {final_sim:.2f}."
        )
        if notes:
            thinking += " " + " ".join(notes)
        return Decision(
            step_index=ctx.step_index,
            viewpoint_id=ctx.observation.viewpoint_id,
            thinking=thinking,
            planning=self._planning(subs, progress.index, progress.moves) + " I stop here.",
            action=Action.stop(),
            sub_goal=sub.text,
        )

    def _move(
        self, ctx: DecisionContext, view: _View, progress: _Progress, scored: list[_Scored], notes: list[str]
    ) -> Decision:
        sub = view.subs[progress.index]
        best = scored[0]
        runner = scored[1] if len(scored) > 1 else None
        ctx.policy_state["walked"] = _number(ctx.policy_state.get("walked")) + float(
            best.line.distance or 0.0
        )
        why = ", ".join(f"{k} {v:+.2f}" for k, v in best.parts.items() if abs(v) >= 0.01)
        thinking = (
            f"{'I reached the landmark of the previous step, so now' if progress.advanced else 'Now'} I follow "
            f"'{sub.text}'. The best option is {best.line.render() or best.line.direction} "
            f"(score {best.score:.2f}: {why})"
        )
        if runner is not None:
            thinking += f"; the runner-up was {runner.line.direction} ({runner.score:.2f})"
        thinking += "."
        if notes:
            thinking += " " + " ".join(notes)
        plan = self._planning(view.subs, progress.index, progress.moves)
        return Decision(
            step_index=ctx.step_index,
            viewpoint_id=ctx.observation.viewpoint_id,
            thinking=thinking,
            planning=plan + f" Next I move {best.line.direction} toward '{best.line.text[:80]}'.",
            action=Action.move(best.line.viewpoint_id),
            sub_goal=sub.text,
        )

    # ---------------------------------------------------------------------------------------------------
    def _budget(self, n_subs: int, idx: int) -> int:
        """Moves we expect to spend on one sub-instruction before moving on without seeing its landmark."""
        return max(1, math.ceil(self.params.expected_moves / n_subs))

    @staticmethod
    def _here_texts(ctx: DecisionContext) -> list[str]:
        obs = ctx.observation
        texts = [v.text for v in obs.views if v.text]
        if obs.description:
            texts.append(obs.description)
        if obs.objects:
            texts.append(", ".join(dict.fromkeys(o.name for o in obs.objects)))
        return texts

    def _stop_reason(
        self,
        moves: int,
        idx: int,
        n_subs: int,
        final_sim: float,
        stop_bias: float,
        lines: list[CandidateLine],
        ctx: DecisionContext,
        learned: StopEstimate | None = None,
    ) -> str | None:
        p = self.params
        if stop_bias >= p.experience_stop and moves >= 1:
            return "Past experience says this place is the destination"
        if ctx.step_index >= ctx.max_steps - 1:
            return f"This is my last allowed step ({ctx.max_steps})"
        if not lines:
            return "There is nowhere to go from here"
        if learned is not None:
            return "Stopping here is the better bet: " + _odds(learned, moves) if learned.stop else None
        if moves >= p.max_moves:
            return f"I have walked {moves} moves, the usual length of such a route"
        if moves >= p.min_moves and idx >= n_subs - 1 and final_sim + stop_bias >= p.stop_similarity:
            return "I am on the last part of the instruction and its target is in view"
        return None

    def _score(
        self,
        ctx: DecisionContext,
        line: CandidateLine,
        vec: np.ndarray,
        sub_vecs: np.ndarray,
        idx: int,
        sub: SubInstruction,
        first_of_sub: bool,
    ) -> _Scored:
        p = self.params
        parts: dict[str, float] = {}
        parts["text"] = p.w_text * float(sub_vecs[idx] @ vec)
        if idx + 1 < len(sub_vecs):
            parts["next"] = p.w_next * float(sub_vecs[idx + 1] @ vec)
        rel = math.degrees(line.relative_heading)
        if first_of_sub and sub.turn is not None:
            diff = abs((rel - sub.turn + 180.0) % 360.0 - 180.0)
            parts["turn"] = p.w_turn * math.cos(math.radians(diff))
        elif ctx.step_index > 0:
            parts["forward"] = p.w_forward * math.cos(math.radians(rel))
        if sub.vertical is not None:
            moved = line.vertical
            parts["stairs"] = p.w_vertical * (1.0 if moved == sub.vertical else -0.5 if moved else -0.2)
        visits = ctx.map.visits(line.viewpoint_id)
        if visits:
            parts["revisit"] = -p.w_revisit * visits
        return _Scored(line, sum(parts.values()), parts)

    def _guidance(self, ctx: DecisionContext, here_vec: np.ndarray) -> list[_Guide]:
        """Decisions from retrieved experiences taken in places like this one, with how much to trust each.

        Decisions before the first corrected one were judged reasonable (all of them when the episode
        succeeded); the corrected decision replaces the wrong one. Trust grows with the landmark similarity
        of the experience and with how closely its scene matches the current place."""
        p = self.params
        guides: list[_Guide] = []
        instr_vecs = self.embedder.embed([ctx.instruction] + [e.instruction for e, _ in ctx.experiences])
        for (exp, sim), instr_vec in zip(ctx.experiences, instr_vecs[1:], strict=True):
            # Advice about a place only carries over to a task that reads like the one it was given for.
            gate = 1.0
            if p.instruction_gate > 0.0:
                closeness = float(instr_vecs[0] @ instr_vec)
                gate = min(max((closeness - p.instruction_gate) / (1.0 - p.instruction_gate), 0.0), 1.0)
                if gate <= 0.0:
                    continue
            rev = exp.revised
            succeeded = bool(exp.outcome and exp.outcome.get("sr", 0.0) >= 1.0)
            if rev is None and not succeeded:
                continue
            scenes = {sc.step_index: sc.description for sc in exp.scenes}
            items: list[tuple[int, str, str, str, str, bool]] = []
            for d in exp.decisions:
                if rev is not None and d.step_index >= rev.step_index:
                    break
                items.append((d.step_index, d.action.type, d.chosen_text, d.chosen_direction, "", False))
            if rev is not None:
                items.append(
                    (
                        rev.step_index,
                        rev.action.type,
                        rev.correct_text,
                        rev.correct_direction,
                        rev.wrong_text,
                        True,
                    )
                )
            texts = [scene_key(scenes.get(i[0], "")) for i in items]
            if not any(texts):
                continue
            vecs = self.embedder.embed([t or "-" for t in texts])
            for item, text, vec in zip(items, texts, vecs, strict=True):
                if not text:
                    continue
                match = float(vec @ here_vec)
                if match < p.scene_match:
                    continue
                trust = (
                    gate * p.w_experience * max(sim, 0.0) * (match - p.scene_match) / (1.0 - p.scene_match)
                )
                if trust <= 0.0:
                    continue
                guides.append(_Guide(item[1], item[2], item[3], item[4], item[5], trust, match))
        return guides

    def _apply_guidance(
        self, guides: list[_Guide], scored: list[_Scored], cand_vecs: np.ndarray, notes: list[str]
    ) -> float:
        """Add experience votes to the candidates; return the stop bias (positive: stop here)."""
        stop_bias = 0.0
        moves = [g for g in guides if g.action == "move" and g.text]
        if moves:
            good = self.embedder.embed([g.text for g in moves])
            bad = self.embedder.embed([g.wrong_text or g.text for g in moves])
            for g, gv, bv in zip(moves, good, bad, strict=True):
                for s, vec in zip(scored, cand_vecs, strict=True):
                    vote = float(vec @ gv) ** 3 - (float(vec @ bv) ** 3 if g.wrong_text else 0.0)
                    if g.direction and g.direction == s.line.direction:
                        vote += 0.3
                    s.parts["experience"] = s.parts.get("experience", 0.0) + g.trust * vote
                    s.score += g.trust * vote
            top = max(moves, key=lambda g: g.trust)
            kind = "a corrected decision" if top.corrected else "a decision that worked"
            notes.append(
                f"Past experience in a place like this (scene match {top.match:.2f}) holds {kind}: "
                f"go {top.direction or 'toward'} '{top.text[:60]}', so I favour options like it."
            )
        for g in guides:
            if g.action == "stop":
                stop_bias += g.trust
            elif g.corrected and g.wrong_text == "" and g.action == "move":
                stop_bias -= g.trust
        if stop_bias > 0.0:
            notes.append(f"Past experience says a place like this is where to stop (weight {stop_bias:.2f}).")
        return stop_bias

    def _lesson_votes(
        self, ctx: DecisionContext, view: _View, progress: _Progress, scored: list[_Scored], notes: list[str]
    ) -> None:
        """Lessons about sub-goals like the current one vote: for candidates that look like (and lie in the
        direction of) a lesson's right way, against those like the way it says was wrong. Each lesson counts by
        its trust and how closely its goal reads like this sub-instruction; the vote is their weighted mean."""
        p = self.params
        if p.w_lesson <= 0.0 or progress.index >= len(ctx.lessons.move) or not scored:
            return
        hits = ctx.lessons.move[progress.index][: p.lesson_shots]
        if not hits:
            return
        weights = np.array([h.lesson.trust * max(h.similarity, 0.0) ** p.lesson_goal_power for h in hits])
        if weights.sum() <= 0.0:
            return
        dirs = np.array([s.line.direction for s in scored])  # `scored` is still in the order of view.lines
        votes = self._text_votes(view.cand_vecs, hits, weights, dirs)
        for s, vote in zip(scored, votes, strict=True):
            if abs(vote) >= 1e-6:
                s.parts["lesson"] = float(vote)
                s.score += float(vote)
        top = int(np.argmax(weights))
        notes.append(
            f"Lessons from tasks like '{view.subs[progress.index].text[:60]}' ({len(hits)}): {hits[top].lesson.render()}"
        )

    def _option_votes(
        self, judge: OptionJudge, view: _View, progress: _Progress, scored: list[_Scored], notes: list[str]
    ) -> None:
        """Judgments of options like each candidate under sub-goals like the current one vote: +1 where such an
        option was the way, -1 where it was not; each counts by its trust and a softmax of its similarity."""
        p = self.params
        if p.w_option <= 0.0 or p.option_shots <= 0 or not scored:
            return
        # A vote lies within ±w_option, so an option scoring more than 2 × w_option below the best cannot be
        # chosen whatever its judgments say: it is not asked about (the decision is the same, the query smaller).
        top = max(s.score for s in scored)
        asked = [i for i, s in enumerate(scored) if s.score >= top - 2.0 * p.w_option]
        if len(asked) < 2:  # only the best can win: its vote would change its score, never the choice
            return
        goal = self.embedder.embed([view.subs[progress.index].text])[0]
        found = judge.near(goal, view.cand_vecs[asked], p.option_shots)  # `scored` is in view.lines' order
        voted: list[tuple[float, int, _Scored]] = []
        for s, all_hits in zip([scored[i] for i in asked], found, strict=True):
            hits = [h for h in all_hits if h.similarity >= p.option_floor]
            if not hits:
                continue
            sims = np.array([h.similarity for h in hits])
            weights = np.array([h.lesson.trust for h in hits]) * np.exp(
                p.option_sharpness * (sims - sims.max())
            )
            if weights.sum() <= 0.0:
                continue
            verdicts = np.array([1.0 if h.lesson.verdict == "the_way" else -1.0 for h in hits])
            vote = p.w_option * float(weights @ verdicts / weights.sum())
            s.parts["options"] = vote
            s.score += vote
            voted.append((vote, len(hits), s))
        if voted:
            vote, n, best = max(voted, key=lambda v: v[0])
            notes.append(
                f"The {n} judgments of options like {best.line.direction} '{best.line.text[:60]}' under tasks "
                f"like '{view.subs[progress.index].text[:60]}' say it {'was' if vote > 0 else 'was not'} the "
                f"way (weight {vote:+.2f})."
            )

    def _text_votes(
        self, cand_vecs: np.ndarray, hits: list[LessonHit], weights: np.ndarray, dirs: np.ndarray
    ) -> np.ndarray:
        """For each candidate: how much it reads like (and lies in the direction of) the lessons' right ways,
        less how much like the ways they say were wrong, weighted by the lessons' weights."""
        p = self.params
        right, wrong = self._look_vectors(hits)
        has_wrong = np.array(
            [1.0 if (h.lesson.wrong_text or h.lesson.wrong_direction) else 0.0 for h in hits]
        )
        floor = p.lesson_text_floor
        k_right = np.clip((cand_vecs @ right.T - floor) / (1.0 - floor), 0.0, None)
        k_wrong = np.clip((cand_vecs @ wrong.T - floor) / (1.0 - floor), 0.0, None) * has_wrong[None, :]
        same_right = dirs[:, None] == np.array([h.lesson.right_direction for h in hits])[None, :]
        same_wrong = dirs[:, None] == np.array([h.lesson.wrong_direction for h in hits])[None, :]
        k_right = k_right * (1.0 + p.lesson_direction * same_right)
        k_wrong = k_wrong * (1.0 + p.lesson_direction * same_wrong)
        net = (k_right - p.lesson_wrong * k_wrong) @ weights
        return np.asarray(p.w_lesson * net / weights.sum())

    def _look_vectors(self, hits: list[LessonHit]) -> tuple[np.ndarray, np.ndarray]:
        """The embeddings of each move lesson's right and wrong way (`Lesson.look_texts`): those the index kept
        with the lesson, and, for hits that came without them, embedded now."""
        looks: list[np.ndarray | None] = [h.looks for h in hits]
        bare = [i for i, vecs in enumerate(looks) if vecs is None]
        if bare:
            texts = [t for i in bare for t in hits[i].lesson.look_texts()]
            fresh = self.embedder.embed(texts).reshape(len(bare), LOOK_PARTS["move"], -1)
            for i, vecs in zip(bare, fresh, strict=True):
                looks[i] = vecs
        stacked = np.stack([vecs for vecs in looks if vecs is not None])
        return stacked[:, 0], stacked[:, 1]

    def _lesson_stop(self, ctx: DecisionContext, view: _View, notes: list[str]) -> float:
        """Stop lessons about places like this one under a like-worded final target: positive when they say it
        was the destination, negative when they say to keep going."""
        p = self.params
        hits = ctx.lessons.stop
        if p.w_lesson_stop <= 0.0 or not hits:
            return 0.0
        places = self.embedder.embed([h.lesson.place or "-" for h in hits])
        floor = p.lesson_place_floor
        near = np.clip((places @ view.scene_vec - floor) / (1.0 - floor), 0.0, None)
        weights = near * np.array(
            [h.lesson.trust * max(h.similarity, 0.0) ** p.lesson_goal_power for h in hits]
        )
        if weights.sum() <= 1e-6:
            return 0.0
        verdict = np.array([1.0 if h.lesson.verdict == "stop_here" else -1.0 for h in hits])
        bias = p.w_lesson_stop * float(weights @ verdict) / (float(weights.sum()) + 1.0)
        if abs(bias) >= 0.01:
            notes.append(
                f"Stop lessons for places like this say {'stop' if bias > 0 else 'keep going'} (weight {bias:+.2f})."
            )
        return bias

    @staticmethod
    def _planning(subs: list[SubInstruction], idx: int, moves: int) -> str:
        done = "; ".join(s.text for s in subs[:idx]) or "nothing yet"
        todo = "; ".join(s.text for s in subs[idx + 1 :]) or "nothing after it"
        return f"Done: {done}. Current ({moves} moves so far): {subs[idx].text}. Then: {todo}."
