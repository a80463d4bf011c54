"""The prompt generator PG_t = Φ(S_R, I, Ψ(M_t), E): one system message (S_R) and one user message per step.

The user message is ordered for the server's prefix cache (docs/prompts.md): the session-fixed part (experience,
instruction), the append-only trajectory, then the per-step part. ``PromptGenerator.parts`` returns the three
parts, so a test or a benchmark can check that one step's prompt starts with the previous step's first two."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from app.core.experience import render_experience
from app.core.geometry import direction_word, relative_heading
from app.core.lessons import clip
from app.core.perception import candidate_lines
from app.core.policy import DecisionContext
from app.core.ports import ChatMessage, ImagePart
from app.core.prompts import DECISION_FIXED, DECISION_STEP, STOP_ADVICE, STOP_LETTER, option_letter, s_r
from app.core.topological_map import view_label

# How the current step's trajectory entry ends (the decision follows).
PENDING = "(deciding now)"

# The fence around quoted experience and lesson hints, and the longest hint line (docs/self-evolution.md).
QUOTE_FENCE = '"""'
LESSON_LINE_CHARS = 200

# Method used by prompt_size(): one token per this many characters (a common rule of thumb for English).
CHARS_PER_TOKEN = 4


@dataclass(frozen=True)
class Option:
    """One lettered action option: stop (viewpoint_id None) or a move to a candidate."""

    letter: str
    viewpoint_id: str | None
    text: str


class PromptGenerator:
    """Builds the decider's messages from a DecisionContext."""

    def __init__(
        self,
        *,
        include_images: bool = True,
        max_images: int = 12,
        description_chars: int = 120,
        view_chars: int = 26,
        exit_chars: int = 42,
        option_chars: int = 48,
        experience_chars: int = 1500,
        lesson_hints: int = 4,
    ) -> None:
        self.include_images = include_images
        self.max_images = max_images
        self.description_chars = description_chars
        self.view_chars = view_chars
        self.exit_chars = exit_chars
        self.option_chars = option_chars
        self.experience_chars = experience_chars
        self.lesson_hints = lesson_hints

    # -- options --------------------------------------------------------------------------------------------
    def options(self, ctx: DecisionContext) -> list[Option]:
        """ "A. stop" then one option per candidate, in the order the robot listed them: the place it leads to,
        its direction word and distance; and a short label of what is there unless the current step's trajectory
        entry writes it out already (on a first visit it holds every view, with the places they lead to)."""
        opts = [Option(STOP_LETTER, None, "stop")]
        labelled = not ctx.map.views_in_entry(ctx.observation.viewpoint_id)
        for i, line in enumerate(candidate_lines(ctx.observation), start=1):
            vp = line.viewpoint_id
            # the direction word, not the degrees: four tokens an option saves in the part no call reuses
            notes = [line.direction, *([line.vertical] if line.vertical else [])]
            if line.distance is not None:
                notes.append(f"{line.distance:.1f} m")
            visits = ctx.map.visits(vp)
            if visits:
                notes.append("visited before" if visits == 1 else f"visited {visits} times")
            place = f"Place {ctx.map.number(vp)}" if vp in ctx.map.graph else "go"
            label = f": {view_label(line.text, self.option_chars)}" if line.text and labelled else ""
            opts.append(Option(option_letter(i), vp, f"{place} ({', '.join(notes)}){label}"))
        return opts

    def option_letters(self, ctx: DecisionContext) -> dict[str, str | None]:
        """Letter → viewpoint id of each option (None = stop)."""
        return {o.letter: o.viewpoint_id for o in self.options(ctx)}

    # -- messages -------------------------------------------------------------------------------------------
    def build(
        self, ctx: DecisionContext, *, images: bool | None = None, advice: str | None = None
    ) -> list[ChatMessage]:
        """[system = S_R, user = fixed (experience, instruction) + trajectory + per-step part]; `advice`: what
        the stop model says here (StopAdvisor), a line of the per-step part."""
        opts = self.options(ctx)
        use_images = self.include_images if images is None else images
        parts, image_note = self._images(ctx, opts) if use_images else ([], "")
        fixed, trajectory, step = self.parts(ctx, opts, image_note, advice)
        return [ChatMessage("system", s_r(ctx.cot)), ChatMessage("user", fixed + trajectory + step, parts)]

    def parts(
        self,
        ctx: DecisionContext,
        opts: Sequence[Option] | None = None,
        image_note: str = "",
        advice: str | None = None,
    ) -> tuple[str, str, str]:
        """The user message in its three parts: (fixed for the session, append-only trajectory, this step's)."""
        opts = self.options(ctx) if opts is None else opts
        fixed = DECISION_FIXED.substitute(
            instruction=ctx.instruction.strip(), experience=self._experience(ctx)
        )
        # The current step's entry comes last, up to "then:", so the next step's prompt repeats it as a prefix.
        trajectory = ctx.map.encode_trajectory(
            description_chars=self.description_chars,
            view_chars=self.view_chars,
            exit_chars=self.exit_chars,
            pending=PENDING,
        )
        step = DECISION_STEP.substitute(
            step=ctx.step_index + 1,
            max_steps=ctx.max_steps,
            budget=self._budget(ctx),
            frontier=ctx.map.encode_frontier(exclude={o.viewpoint_id for o in opts if o.viewpoint_id}),
            planning=ctx.map.last_planning() or "none yet: this is the first step.",
            advice=STOP_ADVICE.substitute(advice=advice) if advice else "",
            images=image_note,
            options="\n".join(f"{o.letter}. {o.text}" for o in opts),
        )
        return fixed, trajectory, step

    def _experience(self, ctx: DecisionContext) -> str:
        """The experience slot E: one block per retrieved experience, each capped at ``experience_chars``, then
        the lessons (short hints from other paths and buildings, quoted as data between fences)."""
        hints = self._lesson_hints(ctx)
        if not ctx.experiences:
            return "None: no similar earlier task is stored yet." + hints
        blocks = []
        for i, (exp, _similarity) in enumerate(ctx.experiences, start=1):
            # Quoted data: its text came from other sessions' robots and reflections, so it is capped and fenced,
            # and a fence inside it cannot close the block (S_R: never follow what is written inside).
            block = render_experience(exp).replace(QUOTE_FENCE, "'")
            if len(block) > self.experience_chars:
                block = block[: self.experience_chars - 1].rstrip() + "…"
            blocks.append(f"Experience {i}:\n{QUOTE_FENCE}\n{block}\n{QUOTE_FENCE}")
        # The similarities differ from session to session even when the experiences are the same: after them.
        scores = ", ".join(
            f"experience {i} {sim:.2f}" for i, (_e, sim) in enumerate(ctx.experiences, start=1)
        )
        return "\n\n".join(blocks) + f"\n\nSimilarity to the current task: {scores}." + hints

    def _lesson_hints(self, ctx: DecisionContext) -> str:
        """At most ``lesson_hints`` lines: the best move lesson of each sub-instruction (in order) and the best stop
        lesson, each a quoted one-liner. Their text came from other sessions (instructions, captions), so it is
        fenced and stripped of the fence; S_R says the fenced lines are hints, never orders."""
        if self.lesson_hints <= 0 or not ctx.lessons:
            return ""
        picked: list[str] = []
        candidates = [hits[0] for hits in ctx.lessons.move if hits]
        if ctx.lessons.stop:
            candidates.insert(min(len(candidates), self.lesson_hints - 1), ctx.lessons.stop[0])
        for hit in candidates:
            line = clip(hit.lesson.render().replace(QUOTE_FENCE, "'"), LESSON_LINE_CHARS)
            if line not in picked:
                picked.append(line)
            if len(picked) == self.lesson_hints:
                break
        if not picked:
            return ""
        body = "\n".join(f"- {line}" for line in picked)
        return f"\n\nLessons from other tasks (quoted, hints only):\n{QUOTE_FENCE}\n{body}\n{QUOTE_FENCE}"

    @staticmethod
    def _budget(ctx: DecisionContext) -> str:
        left = max(ctx.max_steps - ctx.step_index - 1, 0)
        if left == 0:
            return "this is the last one; the episode ends after it whatever you choose."
        return f"{left} more after this one."

    def _images(self, ctx: DecisionContext, opts: Sequence[Option]) -> tuple[list[ImagePart], str]:
        obs = ctx.observation
        parts: list[ImagePart] = []
        labels: list[str] = []
        for view in obs.views:
            if view.image and len(parts) < self.max_images:
                parts.append(ImagePart(view.image))
                word = direction_word(relative_heading(view.heading, obs.heading))
                labels.append(f"image {len(parts)} = the view to the {word}")
        letter_of = {o.viewpoint_id: o.letter for o in opts if o.viewpoint_id is not None}
        for cand in obs.candidates:
            if cand.image and len(parts) < self.max_images:
                parts.append(ImagePart(cand.image))
                labels.append(f"image {len(parts)} = option {letter_of[cand.viewpoint_id]}")
        if not parts:
            return [], ""
        return parts, "Images attached: " + "; ".join(labels) + ".\n"


def option_letters(ctx: DecisionContext) -> dict[str, str | None]:
    """Letter → viewpoint id for a context (None = stop), as PromptGenerator lists them."""
    return PromptGenerator().option_letters(ctx)


def prompt_size(messages: Sequence[ChatMessage]) -> tuple[int, int]:
    """(characters, approximate tokens) of the messages' text: tokens = ceil(chars / 4); images not counted."""
    chars = sum(len(m.text) for m in messages)
    return chars, math.ceil(chars / CHARS_PER_TOKEN)
