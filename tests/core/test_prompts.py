"""The prompt templates render and their output schemas are valid JSON Schema with bounded strings."""

from __future__ import annotations

from typing import Any

import jsonschema
import pytest

from app.core import prompts
from app.core.prompts import (
    decision_schema,
    describe_outcome,
    landmark_schema,
    option_letter,
    reflection_schema,
    render_landmark_user,
    render_reflection_user,
    render_scene_user,
    scene_schema,
)


def _strings(schema: dict[str, Any]) -> list[dict[str, Any]]:
    """Every free-text string sub-schema (enums are bounded by their values)."""
    found: list[dict[str, Any]] = []
    if schema.get("type") == "string" and "enum" not in schema:
        found.append(schema)
    for sub in schema.get("properties", {}).values():
        found.extend(_strings(sub))
    if isinstance(schema.get("items"), dict):
        found.extend(_strings(schema["items"]))
    return found


ALL_SCHEMAS = {
    "decision_cot": decision_schema(["A", "B", "C"], cot=True),
    "decision_no_cot": decision_schema(["A", "B"], cot=False),
    "scene": scene_schema(),
    "reflection": reflection_schema(4),
    "reflection_enum": reflection_schema(2, ["stop", "vp1", "vp2"]),
    "landmarks": landmark_schema(),
    "landmarks_vocab": landmark_schema(["kitchen", "sofa", "stairs"]),
}


@pytest.mark.parametrize("name", sorted(ALL_SCHEMAS))
def test_schema_is_valid_closed_and_bounded(name: str) -> None:
    schema = ALL_SCHEMAS[name]
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["type"] == "object"
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == set(schema["properties"])
    for sub in _strings(schema):
        assert isinstance(sub.get("maxLength"), int) and sub["maxLength"] <= 500, (name, sub)


def test_decision_schema_accepts_listed_letters_only() -> None:
    schema = decision_schema(["A", "B", "C"])
    jsonschema.validate({"thinking": "I see the door.", "planning": "Go through it.", "action": "B"}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"thinking": "t", "planning": "p", "action": "D"}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(
            {"thinking": "x" * (prompts.DECISION_THINKING_MAX + 1), "planning": "p", "action": "A"}, schema
        )
    no_cot = decision_schema(["A", "B"], cot=False)
    assert list(no_cot["properties"]) == ["action"]
    jsonschema.validate({"action": "A"}, no_cot)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"action": "A", "thinking": "extra"}, no_cot)
    with pytest.raises(ValueError):
        decision_schema([])


def test_reflection_and_landmark_schemas_bound_their_values() -> None:
    schema = reflection_schema(3)
    good = {"step_index": 2, "reason": "r", "thinking": "t", "planning": "p", "action": "vp4"}
    jsonschema.validate(good, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**good, "step_index": 3}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**good, "action": "vp9"}, reflection_schema(3, ["stop", "vp4"]))
    lm = landmark_schema(["kitchen", "sofa"])
    jsonschema.validate({"landmarks": ["sofa", "kitchen"]}, lm)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"landmarks": ["garage"]}, lm)
    big = landmark_schema([f"term{i}" for i in range(prompts.ENUM_LIMIT + 1)])
    assert "enum" not in big["properties"]["landmarks"]["items"]


def test_option_letters_run_past_z() -> None:
    assert [option_letter(i) for i in (0, 1, 25, 26, 27, 51, 52)] == ["A", "B", "Z", "AA", "AB", "AZ", "BA"]
    assert len({option_letter(i) for i in range(65)}) == 65


def test_system_prompts_state_inputs_outputs_and_format() -> None:
    for text in (prompts.S_R_COT, prompts.S_R_NO_COT):
        for section in (
            "'Instruction'",
            "'Trajectory'",
            "'Seen but not visited'",
            "'Previous planning'",
            "'Past experience'",
            "'Action options'",
            "Option A is always stop",
        ):
            assert section in text
    assert '"thinking"' in prompts.S_R_COT and '"planning"' in prompts.S_R_COT
    assert '"thinking"' not in prompts.S_R_NO_COT and '"action"' in prompts.S_R_NO_COT
    assert prompts.s_r(True) is prompts.S_R_COT and prompts.s_r(False) is prompts.S_R_NO_COT
    assert "FIRST" in prompts.S_REF and '"step_index"' in prompts.S_REF
    assert '"landmarks"' in prompts.S_L and '"description"' in prompts.S_M


def test_user_templates_render_every_field() -> None:
    refl = render_reflection_user(
        instruction="  Go up the stairs. ",
        map_text="Trajectory: Place 0 -> Place 1",
        decisions="Step 0: moved to vp1",
        outcome=describe_outcome({"ne": 6.2, "sr": 0.0}),
    )
    assert "Instruction: Go up the stairs." in refl and "Place 0 -> Place 1" in refl
    assert "Step 0: moved to vp1" in refl and "ne=6.20" in refl and "did not stop at the goal" in refl
    assert "$" not in refl
    lm = render_landmark_user("Pass the sofa.", ["sofa", "kitchen"])
    assert "Vocabulary: sofa, kitchen" in lm and "Instruction: Pass the sofa." in lm
    scene = render_scene_user("left", "a red couch")
    assert "looks left" in scene and "a red couch" in scene
    assert "caption" not in render_scene_user("ahead")
    with pytest.raises(KeyError):
        prompts.DECISION_FIXED.substitute(instruction="only one field")
    with pytest.raises(KeyError):
        prompts.DECISION_STEP.substitute(step=1)


def test_fixed_parts_come_first_in_every_user_template() -> None:
    """What is the same for every call of a kind leads its user message (a prefix cache reuses it)."""
    lm_a = render_landmark_user("Pass the sofa.", ["sofa", "kitchen"])
    lm_b = render_landmark_user("Go up the stairs.", ["sofa", "kitchen"])
    assert lm_a.startswith("Vocabulary: sofa, kitchen") and lm_b.startswith("Vocabulary: sofa, kitchen")
    assert render_scene_user("left").startswith('Describe the scene as JSON {"description": "..."}.')
    fixed = prompts.DECISION_FIXED.substitute(instruction="Go.", experience="None.")
    assert fixed.index("Past experience:") < fixed.index("Instruction:") < fixed.index("Trajectory")
    assert "Instruction" not in prompts.DECISION_STEP.template


def test_describe_outcome_from_feedback_and_nothing() -> None:
    text = describe_outcome(None, {"success": False, "comment": "stopped one room short"})
    assert "a person says it failed" in text and "stopped one room short" in text
    assert describe_outcome(None, None) == "no evaluation is available"


def test_description_head_takes_whole_lines_that_fit() -> None:
    from app.core.topological_map import description_head

    text = "a hall with a red rug\nleft: a kitchen with a fridge\nright: a long corridor with many doors"
    assert description_head(text, 60) == ("a hall with a red rug left: a kitchen with a fridge", 2)
    assert description_head(text, 200) == (" ".join(text.split()), 3)
    head, lines = description_head("x" * 300, 50)
    assert lines == 0 and len(head) == 50 and head.endswith("…")
