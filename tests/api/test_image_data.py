"""Images only as data: a step's images are base64 or `data:image/...;base64,` URLs. A remote URL (http, https,
file, ftp, any scheme but data:) is a 422 with a sentence, and the LLM client never forwards one: an LLM server
that fetches URLs would otherwise fetch whatever a robot names (SSRF)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.adapters.openai_chat import image_url
from app.core.observation import Candidate, View
from app.core.ports import ImagePart
from tests import house
from tests.service import AppFactory, error_of, running

REMOTE = [
    "http://169.254.169.254/latest/meta-data/",
    "https://example.org/a.png",
    "HTTPS://example.org/a.png",
    "file:///etc/passwd",
    "ftp://example.org/a.jpg",
    "gopher://example.org/",
    "//example.org/a.png",
    " http://example.org/a.png",
    "data:text/html;base64,PGgxPmhpPC9oMT4=",
    "data:image/png,not-base64",
]
DATA = [
    "aGVsbG8=",
    "/9j/4AAQSkZJRg",
    "iVBORw0KGgo\nAAAA",
    "data:image/png;base64,iVBORw0KGgo=",
    "DATA:image/jpeg;base64,/9j/",
]


@pytest.mark.parametrize("image", REMOTE)
def test_a_remote_or_non_image_url_is_refused_with_a_sentence(image: str) -> None:
    for model in (
        lambda: View(heading=0.0, image=image),
        lambda: Candidate(viewpoint_id="c", heading=0.0, image=image),
    ):
        with pytest.raises(ValidationError) as info:
            model()
        assert "base64" in str(info.value) and "never fetches" in str(info.value)


def test_base64_and_data_urls_are_images() -> None:
    for image in DATA:
        assert View(heading=0.0, image=image).image == image
        assert Candidate(viewpoint_id="c", heading=0.0, image=image).image == image
    assert View(heading=0.0).image is None


def test_the_llm_client_never_forwards_a_remote_url() -> None:
    """Observations stored before the rule may hold URLs: the client leaves them out of the prompt."""
    assert image_url(ImagePart("/9j/4AAQSkZJRg")) == "data:image/jpeg;base64,/9j/4AAQSkZJRg"
    assert image_url(ImagePart("data:image/png;base64,iVBORw0KGgo=")) == "data:image/png;base64,iVBORw0KGgo="
    for remote in REMOTE:
        assert image_url(ImagePart(remote)) is None


async def test_a_step_with_a_remote_image_is_a_422_and_stores_nothing(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        sid = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()["id"]
        observation = house.observation("hall0")
        observation["views"][0]["image"] = "http://169.254.169.254/latest/meta-data/"
        refused = await client.post(
            f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": observation}
        )
        assert refused.status_code == 422 and error_of(refused) == "ValidationError"
        detail = refused.json()["detail"]
        assert detail.startswith("observation.views.0.image: ") and "never fetches" in detail
        assert (await client.get(f"/v1/sessions/{sid}")).json()["step_count"] == 0
        observation["views"][0]["image"] = "data:image/png;base64,iVBORw0KGgo="
        taken = await client.post(
            f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": observation}
        )
        assert taken.status_code == 200
        assert (await client.get(f"/v1/sessions/{sid}")).json()["step_count"] == 1
