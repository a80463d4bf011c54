"""D_t = MLLM(S_M, O_t): text for the map, from captions or, with a vision LLM, from images."""

from __future__ import annotations

import asyncio

from app.core.decision import TokenUsage
from app.core.geometry import direction_word, relative_heading
from app.core.observation import Observation
from app.core.perception import has_images, scene_description
from app.core.ports import ChatMessage, ChatModel, ImagePart, LLMError, as_completion
from app.core.prompts import S_M, render_scene_user, scene_schema


class SceneDescriber:
    """Text observations pass through; image views are captioned by a vision-capable LLM when one is set."""

    def __init__(self, llm: ChatModel | None = None, *, max_images: int = 8) -> None:
        self.llm = llm if llm is not None and llm.supports_vision else None
        self.max_images = max_images

    async def describe(self, observation: Observation) -> str:
        text, _usage = await self.describe_counted(observation)
        return text

    async def describe_counted(self, observation: Observation) -> tuple[str, TokenUsage]:
        """describe(), with what its LLM calls cost (nothing when no image was captioned)."""
        base = scene_description(observation)
        if self.llm is None or not has_images(observation):
            return base, TokenUsage()
        views = [v for v in observation.views if v.image][: self.max_images]
        results = await asyncio.gather(
            *(self._caption(observation, v.heading, v.image, v.text) for v in views)
        )
        usage = TokenUsage()
        for _caption, spent in results:
            usage = usage + spent
        extra = [c for c, _spent in results if c]
        return ("\n".join([base, *extra]) if extra else base), usage

    async def _caption(
        self, obs: Observation, heading: float, image: str | None, hint: str | None
    ) -> tuple[str, TokenUsage]:
        from app.core.decider import parse_json_object

        assert self.llm is not None and image is not None
        direction = direction_word(relative_heading(heading, obs.heading))
        messages = [
            ChatMessage("system", S_M),
            ChatMessage("user", render_scene_user(direction, hint), images=[ImagePart(image)]),
        ]
        usage = TokenUsage()
        try:
            result = as_completion(
                await self.llm.complete(messages, json_schema=scene_schema(), max_tokens=200)
            )
            usage = result.usage
            return f"{direction}: {str(parse_json_object(result.text)['description']).strip()}", usage
        except (LLMError, ValueError, KeyError, TypeError):
            return "", usage
