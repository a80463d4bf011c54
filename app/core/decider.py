"""The multi-step decider <T_t, P_t, A_t> = MLLM(PG_t), its tolerant JSON parsing, and the LLM landmark extractor."""

from __future__ import annotations

import ast
import asyncio
import json
import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from app.core.decision import Action, Decision, TokenUsage
from app.core.policy import DecisionContext, StopAdvisor
from app.core.ports import ChatMessage, ChatModel, LLMError, LLMTimeout, as_completion
from app.core.prompting import PromptGenerator
from app.core.prompts import (
    COT_FORM,
    NO_COT_FORM,
    REPAIR_USER,
    S_L,
    decision_schema,
    landmark_schema,
    render_landmark_user,
)

log = logging.getLogger(__name__)

NOT_REQUESTED_THINKING = "Not requested: chain of thought is off for this session."
NOT_REQUESTED_PLANNING = "Not requested: chain of thought is off for this session."
_NO_COT_MAX_TOKENS = 96
_ECHO_CHARS = 600
# Longest thinking/planning kept from a model that ignores the schema's maxLength.
_FIELD_CHARS = 4000


# =============================================================================================================
# tolerant JSON parsing
# =============================================================================================================
_FENCE = re.compile(r"```[a-zA-Z0-9_-]*\s*\n?(.*?)```", re.DOTALL)
_TRAILING_COMMA = re.compile(r",(\s*[}\]])")


def parse_json_object(text: str) -> dict[str, Any]:
    """The first JSON object in an LLM answer, tolerating fences, prose, single quotes, trailing commas, raw
    control characters in strings and Python literals, and closing an object cut off by max_tokens.
    Raises ValueError when there is none."""
    if not text or not text.strip():
        raise ValueError("the answer is empty")
    candidates: list[str] = [m.group(1) for m in _FENCE.finditer(text)]
    candidates.append(text)
    for chunk in candidates:
        start = chunk.find("{")
        while start != -1:
            obj = _object_at(chunk, start)
            if obj is not None:
                return obj
            start = chunk.find("{", start + 1)
    raise ValueError("no JSON object found in the answer")


def _object_at(text: str, start: int) -> dict[str, Any] | None:
    end = _matching_brace(text, start)
    raw = text[start : end + 1] if end is not None else _close_truncated(text[start:])
    for attempt in (raw, _TRAILING_COMMA.sub(r"\1", raw)):
        try:
            value = json.loads(
                attempt, strict=False
            )  # raw newlines inside strings (llama.cpp grammars allow them)
        except ValueError:
            pass
        else:
            return value if isinstance(value, dict) else None
    try:  # single quotes, True/False/None: a Python literal
        pyish = re.sub(r"\btrue\b", "True", re.sub(r"\bfalse\b", "False", re.sub(r"\bnull\b", "None", raw)))
        value = ast.literal_eval(_TRAILING_COMMA.sub(r"\1", pyish))
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return None
    return value if isinstance(value, dict) else None


def _matching_brace(text: str, start: int) -> int | None:
    """Index of the brace closing the one at ``start`` (quotes of either kind respected), or None."""
    depth = 0
    quote: str | None = None
    escaped = False
    for i in range(start, len(text)):
        ch = text[i]
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "{[":
            depth += 1
        elif ch in "}]":
            depth -= 1
            if depth == 0:
                return i
    return None


def _close_truncated(text: str) -> str:
    """Close an unterminated string and the open brackets of an answer cut off mid-object."""
    stack: list[str] = []
    quote: str | None = None
    escaped = False
    for ch in text:
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "{[":
            stack.append("}" if ch == "{" else "]")
        elif ch in "}]" and stack:
            stack.pop()
    out = text.rstrip()
    if escaped:
        out = out[:-1]
    if quote:
        out += quote
    out = out.rstrip().rstrip(",:")
    return out + "".join(reversed(stack))


# =============================================================================================================
# the decider
# =============================================================================================================
_LABEL = re.compile(
    r"^\s*\**\s*(thinking|thought|planning|new planning|plan|action)\s*\**\s*[:：]\s*(.*)$", re.I
)
_LETTER = re.compile(r"^\(?([A-Z]{1,2})\)?(?:[.:)\s]|$)")
_OPTION_WORD = re.compile(r"^(?:option|answer|choice)\s+", re.I)


@dataclass
class _Answer:
    thinking: str
    planning: str
    action: Action


class MultiStepDecider:
    """Policy "llm": prompt → LLM (JSON schema) → tolerant parse → validate → one repair round → safe fallback."""

    name = "llm"

    def __init__(
        self,
        llm: ChatModel,
        generator: PromptGenerator,
        *,
        repair_rounds: int = 1,
        max_tokens: int = 256,
        temperature: float = 0.0,
        advisor: StopAdvisor | None = None,
    ) -> None:
        self.llm = llm
        self.generator = generator
        self.advisor = advisor  # the stop model's odds, a line of each step's prompt (the built-in policy's)
        self.repair_rounds = max(repair_rounds, 0)
        self.max_tokens = max_tokens
        self.temperature = temperature

    async def decide(self, ctx: DecisionContext) -> Decision:
        """One step's <T, P, A>; never raises for LLM trouble (the Decision is then flagged fallback)."""
        options = self.generator.option_letters(ctx)
        letters = list(options)
        schema = decision_schema(letters, cot=ctx.cot)
        max_tokens = self.max_tokens if ctx.cot else min(self.max_tokens, _NO_COT_MAX_TOKENS)
        advice = None
        if self.advisor is not None and ctx.lessons.stop_states is not None:
            try:
                advice = await asyncio.to_thread(self.advisor.stop_advice, ctx)
            except Exception as exc:  # noqa: BLE001 - a hint never costs the step: decide without it
                log.warning("stop advice failed at step %s, deciding without it: %s", ctx.step_index, exc)
        messages = self.generator.build(ctx, images=self.llm.supports_vision, advice=advice)
        llm_ms = 0.0
        usage = TokenUsage()
        problem = ""
        for round_ in range(self.repair_rounds + 1):
            started = time.perf_counter()
            try:
                result = as_completion(
                    await self.llm.complete(
                        messages, json_schema=schema, max_tokens=max_tokens, temperature=self.temperature
                    )
                )
            except LLMTimeout as exc:
                llm_ms += (time.perf_counter() - started) * 1000.0
                return self._fallback(ctx, f"the LLM timed out: {exc}", llm_ms, usage)
            except LLMError as exc:
                llm_ms += (time.perf_counter() - started) * 1000.0
                return self._fallback(ctx, f"the LLM failed: {exc}", llm_ms, usage)
            llm_ms += (time.perf_counter() - started) * 1000.0
            usage = usage + result.usage
            text = result.text
            answer, problem = interpret_answer(text, options, cot=ctx.cot)
            if answer is not None:
                return Decision(
                    step_index=ctx.step_index,
                    viewpoint_id=ctx.observation.viewpoint_id,
                    thinking=answer.thinking,
                    planning=answer.planning,
                    action=answer.action,
                    llm_ms=llm_ms,
                    usage=usage,
                )
            if round_ < self.repair_rounds:
                messages = [
                    *messages,
                    ChatMessage("assistant", _clip(text, _ECHO_CHARS) or "(empty answer)"),
                    ChatMessage(
                        "user",
                        REPAIR_USER.substitute(
                            problem=problem,
                            form=COT_FORM if ctx.cot else NO_COT_FORM,
                            letters=", ".join(letters),
                        ),
                    ),
                ]
        rounds = self.repair_rounds + 1
        return self._fallback(
            ctx,
            f"the LLM gave no usable answer in {rounds} attempt{'s' if rounds != 1 else ''}: {problem}",
            llm_ms,
            usage,
        )

    def _fallback(
        self, ctx: DecisionContext, why: str, llm_ms: float, usage: TokenUsage | None = None
    ) -> Decision:
        action, what = fallback_action(ctx)
        return Decision(
            step_index=ctx.step_index,
            viewpoint_id=ctx.observation.viewpoint_id,
            thinking=f"Fallback: {why.rstrip('.')}. The safe default is to {what}.",
            planning="Fallback decision: no plan from the LLM at this step.",
            action=action,
            fallback=True,
            llm_ms=llm_ms,
            usage=usage or TokenUsage(),
        )


def fallback_action(ctx: DecisionContext) -> tuple[Action, str]:
    """The nearest candidate not visited yet, else stop; with a phrase saying which."""
    unvisited = [
        (i, c) for i, c in enumerate(ctx.observation.candidates) if not ctx.map.is_visited(c.viewpoint_id)
    ]
    if not unvisited:
        return Action.stop(), "stop, since every candidate has been visited already"
    _, best = min(
        unvisited, key=lambda ic: (ic[1].distance if ic[1].distance is not None else float("inf"), ic[0])
    )
    return Action.move(best.viewpoint_id), f"move to the nearest unvisited candidate {best.viewpoint_id}"


def interpret_answer(text: str, options: dict[str, str | None], *, cot: bool) -> tuple[_Answer | None, str]:
    """(answer, "") when the text names a listed option, else (None, what was wrong as a sentence)."""
    try:
        data: dict[str, Any] = parse_json_object(text)
    except ValueError as exc:
        data = _labelled_fields(text)
        if "action" not in data:
            return None, f"{exc}."
    raw = data.get("action")
    if raw is None:
        return None, 'the JSON object has no "action" field.'
    action = resolve_action(raw, options)
    if action is None:
        shown = _clip(json.dumps(raw) if not isinstance(raw, str) else f'"{raw}"', 80)
        return None, f"the action {shown} is not one of the listed options."
    if not cot:
        return _Answer(NOT_REQUESTED_THINKING, NOT_REQUESTED_PLANNING, action), ""
    thinking = _text_field(data, "thinking", "thought", "reasoning")
    planning = _text_field(data, "planning", "new_planning", "new planning", "plan")
    if not thinking:
        return None, 'the "thinking" field is missing or empty.'
    return _Answer(
        _clip(thinking, _FIELD_CHARS), _clip(planning or "No planning was given.", _FIELD_CHARS), action
    ), ""


def resolve_action(raw: Any, options: dict[str, str | None]) -> Action | None:
    """A listed letter, a candidate's viewpoint id, "stop" (any case) or "Place N" → Action; else None."""
    if isinstance(raw, dict):
        if str(raw.get("type", "")).lower() == "stop":
            return Action.stop()
        raw = raw.get("viewpoint_id") or raw.get("letter") or raw.get("option")
    if not isinstance(raw, str | int) or isinstance(raw, bool):
        return None
    value = str(raw).strip().strip("\"'`*").strip()
    targets = {vp: letter for letter, vp in options.items() if vp is not None}
    if value in options:
        vp = options[value]
        return Action.stop() if vp is None else Action.move(vp)
    if value in targets:
        return Action.move(value)
    lowered = value.lower()
    if lowered in ("stop", "a. stop", "a: stop", "stop here"):
        return Action.stop()
    for vp in targets:
        if vp.lower() == lowered:
            return Action.move(vp)
    match = _LETTER.match(_OPTION_WORD.sub("", value).upper())
    if match and match.group(1) in options:
        vp = options[match.group(1)]
        return Action.stop() if vp is None else Action.move(vp)
    if lowered.startswith("stop"):
        return Action.stop()
    return None


def _labelled_fields(text: str) -> dict[str, Any]:
    """MapGPT-style "Thought: … / New Planning: … / Action: B" lines, for servers that ignore JSON mode."""
    out: dict[str, Any] = {}
    key_of = {
        "thought": "thinking",
        "thinking": "thinking",
        "planning": "planning",
        "new planning": "planning",
        "plan": "planning",
        "action": "action",
    }
    for line in text.splitlines():
        m = _LABEL.match(line)
        if m:
            out.setdefault(key_of[m.group(1).lower()], m.group(2).strip())
    return out


def _text_field(data: dict[str, Any], *keys: str) -> str:
    for key in keys:
        value = data.get(key)
        if isinstance(value, str) and value.strip():
            return value.strip()
        if isinstance(value, list) and value:
            return " ".join(str(v) for v in value).strip()
    return ""


def _clip(text: str, limit: int) -> str:
    text = text.strip()
    return text if len(text) <= limit else text[: limit - 1] + "…"


# =============================================================================================================
# LLM landmark extractor (S_L)
# =============================================================================================================
_WORDS = re.compile(r"[a-z]+(?:[-'][a-z]+)*")


class LLMLandmarkExtractor:
    """L = F(I) by the LLM, kept to the vocabulary; [] on any LLM failure (the caller then uses the matcher).

    With ``require_mention`` (default) only terms the instruction mentions survive; without it, terms the LLM
    inferred come after the mentioned ones, in the LLM's order."""

    def __init__(
        self,
        llm: ChatModel,
        vocabulary: Sequence[str],
        normalise: Callable[[str], str | None] | None = None,
        *,
        max_tokens: int = 160,
        max_ngram: int = 4,
        require_mention: bool = True,
    ) -> None:
        self.llm = llm
        self.vocabulary = tuple(dict.fromkeys(v.strip().lower() for v in vocabulary if v.strip()))
        self._vocab = set(self.vocabulary)
        self.normalise = normalise or self._exact
        self.max_tokens = max_tokens
        self.max_ngram = max_ngram
        # Drop terms the instruction never mentions (after normalisation): a small model invents landmarks.
        self.require_mention = require_mention
        self.last_error: str | None = None

    def _exact(self, term: str) -> str | None:
        term = " ".join(term.lower().split())
        return term if term in self._vocab else None

    async def extract(self, instruction: str) -> list[str]:
        """Vocabulary landmarks in instruction order, duplicates dropped."""
        found, _usage = await self.extract_counted(instruction)
        return found

    async def extract_counted(self, instruction: str) -> tuple[list[str], TokenUsage]:
        """extract(), with what the LLM call cost."""
        self.last_error = None
        usage = TokenUsage()
        messages = [
            ChatMessage("system", S_L),
            ChatMessage("user", render_landmark_user(instruction, self.vocabulary)),
        ]
        try:
            result = as_completion(
                await self.llm.complete(
                    messages, json_schema=landmark_schema(self.vocabulary), max_tokens=self.max_tokens
                )
            )
            usage = result.usage
            data = parse_json_object(result.text)
        except (LLMError, ValueError) as exc:
            self.last_error = str(exc)
            return [], usage
        raw = data.get("landmarks")
        if not isinstance(raw, list):
            self.last_error = 'the answer has no "landmarks" list'
            return [], usage
        kept: list[str] = []
        for item in raw:
            if not isinstance(item, str):
                continue
            term = self.normalise(item)
            if term is not None and term.lower() in self._vocab and term.lower() not in kept:
                kept.append(term.lower())
        order = self._positions(instruction)
        if self.require_mention:
            kept = [t for t in kept if t in order]
        return sorted(kept, key=lambda t: order.get(t, len(instruction) + kept.index(t))), usage

    def _positions(self, instruction: str) -> dict[str, int]:
        """First word position of each vocabulary term in the instruction, longest n-grams first."""
        words = _WORDS.findall(instruction.lower())
        first: dict[str, int] = {}
        for i in range(len(words)):
            for n in range(min(self.max_ngram, len(words) - i), 0, -1):
                term = self.normalise(" ".join(words[i : i + n]))
                if term is not None and term.lower() not in first:
                    first[term.lower()] = i
        return first
