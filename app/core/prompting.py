"""The prompt generator PG_t = Φ(S_R, I, Ψ(M_t), E): one system message (S_R) and one user message per step."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from app.core.experience import render_experience
from app.core.geometry import direction_word, relative_heading
from app.core.perception import candidate_lines, scene_description
from app.core.policy import DecisionContext
from app.core.ports import ChatMessage, ImagePart
from app.core.prompts import DECISION_USER, STOP_LETTER, option_letter, s_r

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
        description_chars: int = 240,
        experience_chars: int = 1500,
    ) -> None:
        self.include_images = include_images
        self.max_images = max_images
        self.description_chars = description_chars
        self.experience_chars = experience_chars

    # -- options --------------------------------------------------------------------------------------------
    def options(self, ctx: DecisionContext) -> list[Option]:
        """ "A. stop" then one option per candidate, in the order the robot listed them."""
        opts = [Option(STOP_LETTER, None, "stop")]
        for i, line in enumerate(candidate_lines(ctx.observation), start=1):
            vp = line.viewpoint_id
            notes: list[str] = []
            if vp in ctx.map.graph:
                notes.append(f"Place {ctx.map.number(vp)}")
            visits = ctx.map.visits(vp)
            if visits:
                notes.append("visited before" if visits == 1 else f"visited {visits} times")
            suffix = f" [{', '.join(notes)}]" if notes else ""
            opts.append(Option(option_letter(i), vp, f"go {line.render()}{suffix}"))
        return opts

    def option_letters(self, ctx: DecisionContext) -> dict[str, str | None]:
        """Letter → viewpoint id of each option (None = stop)."""
        return {o.letter: o.viewpoint_id for o in self.options(ctx)}

    # -- messages -------------------------------------------------------------------------------------------
    def build(self, ctx: DecisionContext, *, images: bool | None = None) -> list[ChatMessage]:
        """[system = S_R, user = instruction + Ψ(M_t) + current place + experience + budget + options]."""
        opts = self.options(ctx)
        use_images = self.include_images if images is None else images
        parts, image_note = self._images(ctx, opts) if use_images else ([], "")
        text = DECISION_USER.substitute(
            instruction=ctx.instruction.strip(),
            map_text=ctx.map.encode(description_chars=self.description_chars),
            current_place=scene_description(ctx.observation),
            experience=self._experience(ctx),
            budget=self._budget(ctx),
            images=image_note,
            step=ctx.step_index + 1,
            options="\n".join(f"{o.letter}. {o.text}" for o in opts),
            letters=", ".join(o.letter for o in opts),
        )
        return [ChatMessage("system", s_r(ctx.cot)), ChatMessage("user", text, parts)]

    def _experience(self, ctx: DecisionContext) -> str:
        if not ctx.experiences:
            return "None: no similar earlier task is stored yet."
        blocks = []
        for i, (exp, similarity) in enumerate(ctx.experiences, start=1):
            block = render_experience(exp, similarity)
            if len(block) > self.experience_chars:
                block = block[: self.experience_chars - 1].rstrip() + "…"
            blocks.append(f"Experience {i}:\n{block}")
        return "\n\n".join(blocks)

    @staticmethod
    def _budget(ctx: DecisionContext) -> str:
        left = max(ctx.max_steps - ctx.step_index - 1, 0)
        head = f"this is step {ctx.step_index + 1} of at most {ctx.max_steps}"
        if left == 0:
            return head + "; it is the last one, the episode ends after it whatever you choose."
        return head + f"; {left} more step{'s' if left != 1 else ''} after this one."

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
