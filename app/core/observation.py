"""What a robot reports at one step (contract v1): absolute angles in radians, distances in metres."""

from __future__ import annotations

import math
import re

from pydantic import BaseModel, ConfigDict, Field, field_validator

MAX_TEXT = 4000
# The longest image a schema admits (base64 or a data:image URL; ~6 MB of JPEG); SEVLN_MAX_IMAGE_CHARS sets a
# lower limit per deployment (2,000,000 by default).
MAX_IMAGE = 8_000_000
# An image is data, never a place to fetch it from: bare base64 (standard or URL-safe alphabet, line breaks
# allowed) or a `data:image/<type>[;param];base64,` URL. Anything else with a scheme (http, https, file, ...) is
# refused: an LLM server that fetches image URLs would fetch whatever a robot names.
_BASE64 = r"[A-Za-z0-9+/_\-\s]*=*\s*"
_IMAGE_DATA = re.compile(
    rf"(?:data:image/[A-Za-z0-9.+-]+(?:;[A-Za-z0-9._=-]+)*;base64,)?{_BASE64}", re.IGNORECASE
)
IMAGE_RULE = (
    "an image must be base64 data or a data:image/...;base64, URL; the server never fetches images, so a URL "
    "(http, https, file or any other scheme) is refused"
)


def is_image_data(value: str) -> bool:
    """True for base64 image data or a `data:image/...;base64,` URL, never for a URL to fetch."""
    return _IMAGE_DATA.fullmatch(value) is not None


def _image_data(value: str | None) -> str | None:
    if value is not None and not is_image_data(value):
        raise ValueError(IMAGE_RULE)
    return value


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number (NaN and infinity are not angles or distances)")
    return value


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="ignore")


class View(_Frozen):
    """One captioned view of the panorama, at an absolute heading and elevation."""

    heading: float
    elevation: float = 0.0
    text: str | None = Field(default=None, max_length=MAX_TEXT)
    image: str | None = Field(default=None, max_length=MAX_IMAGE)

    _check = field_validator("heading", "elevation")(_finite)
    _image = field_validator("image")(_image_data)


class SeenObject(_Frozen):
    """An object the robot detected near its viewpoint."""

    name: str = Field(min_length=1, max_length=200)
    heading: float | None = None
    distance: float | None = None

    @field_validator("heading", "distance")
    @classmethod
    def _finite_opt(cls, value: float | None) -> float | None:
        return None if value is None else _finite(value)


class Candidate(_Frozen):
    """A navigable neighbour viewpoint the agent may move to."""

    viewpoint_id: str = Field(min_length=1, max_length=200)
    heading: float
    elevation: float = 0.0
    distance: float | None = None
    text: str | None = Field(default=None, max_length=MAX_TEXT)
    image: str | None = Field(default=None, max_length=MAX_IMAGE)
    position: tuple[float, float, float] | None = None

    _check = field_validator("heading", "elevation")(_finite)
    _image = field_validator("image")(_image_data)

    @field_validator("distance")
    @classmethod
    def _finite_dist(cls, value: float | None) -> float | None:
        return None if value is None else _finite(value)


class Observation(_Frozen):
    """Everything the agent perceives at one viewpoint."""

    viewpoint_id: str = Field(min_length=1, max_length=200)
    heading: float = 0.0
    elevation: float = 0.0
    position: tuple[float, float, float] | None = None
    description: str | None = Field(default=None, max_length=MAX_TEXT)
    views: list[View] = Field(default_factory=list, max_length=72)
    objects: list[SeenObject] = Field(default_factory=list, max_length=500)
    candidates: list[Candidate] = Field(default_factory=list, max_length=64)

    _check = field_validator("heading", "elevation")(_finite)

    def candidate(self, viewpoint_id: str) -> Candidate | None:
        """The candidate with this id, if listed."""
        for cand in self.candidates:
            if cand.viewpoint_id == viewpoint_id:
                return cand
        return None
