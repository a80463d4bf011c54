"""docs/contract.md against openapi/openapi.json: every JSON example is checked, every operation documented.

How examples are marked in the Markdown: the line right before a fenced ```json (or ```jsonl) block is one of

    <!-- example: POST /v1/sessions request -->
    <!-- example: POST /v1/sessions response 201 -->
    <!-- not-an-api-body: event -->        (a WebSocket stream message; jsonl = several, in stream order)
    <!-- not-an-api-body: error -->        (the error shape, not tied to one operation)

A request is validated against the operation's requestBody schema, a 2xx response against the schema documented
for that status, a 4xx/5xx response against the error body the server really sends (see ERROR_STATUS), and a
jsonl block line by line against the object each line holds. Schemas are read as JSON Schema 2020-12 (what
OpenAPI 3.1 uses) with a referencing Registry, made strict: an object field the schema does not name fails, so a
misspelt field in an example cannot pass.
"""

from __future__ import annotations

import copy
import importlib
import json
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import pytest
from jsonschema import Draft202012Validator, FormatChecker
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

REPO = Path(__file__).resolve().parents[2]
CONTRACT = REPO / "docs" / "contract.md"
OPENAPI = REPO / "openapi" / "openapi.json"
OPENAPI_URI = "urn:sevln:openapi"
HTTP_METHODS = ("get", "put", "post", "patch", "delete")
JSON = "application/json"
JSONL = "application/x-ndjson"
JSON_INFOS = {"json", "jsonl", "ndjson", "jsonc", "json5"}

# What one line of a JSON Lines body holds, per operation (openapi.json has no schema for the lines).
JSONL_LINE_SCHEMA = {
    ("GET", "/v1/experiences/export"): "Experience",
    ("POST", "/v1/experiences/import"): "Experience",
}

# Every error code the server sends, with its status (app/api/errors.py; test_error_codes_match_the_code keeps
# this honest). 500 InternalError comes from the app's catch-all handler, not from an error class.
ERROR_STATUS = {
    "BadRequest": 400,
    "Unauthorized": 401,
    "Forbidden": 403,
    "NotFound": 404,
    "MethodNotAllowed": 405,
    "Conflict": 409,
    "StepOutOfOrder": 409,
    "SessionNotActive": 409,
    "AlreadyFinished": 409,
    "VersionMismatch": 409,
    "QuotaExceeded": 409,
    "PayloadTooLarge": 413,
    "UnsupportedMediaType": 415,
    "ValidationError": 422,
    "PolicyUnavailable": 422,
    "InternalError": 500,
    "Unavailable": 503,
}
ERROR_BODY: dict[str, Any] = {
    "type": "object",
    "properties": {
        "error": {"enum": sorted(ERROR_STATUS)},
        "detail": {"type": "string", "minLength": 2, "pattern": r"[.!?]$"},
    },
    "required": ["error", "detail"],
    "additionalProperties": False,
}

# The stream message of the code's `to_message` (the events service): the v1 fields plus the global `id`
# (an extension), and the `data` each event type carries (the `emit` calls of sessions and the worker).
_ACTION = {
    "oneOf": [
        {
            "type": "object",
            "properties": {"type": {"const": "move"}, "viewpoint_id": {"type": "string"}},
            "required": ["type", "viewpoint_id"],
            "additionalProperties": False,
        },
        {
            "type": "object",
            "properties": {"type": {"const": "stop"}},
            "required": ["type"],
            "additionalProperties": False,
        },
    ]
}
_NULLABLE_STR = {"type": ["string", "null"]}
_METRICS = {"type": ["object", "null"], "additionalProperties": {"type": "number"}}


def _data(**props: Any) -> dict[str, Any]:
    return {"type": "object", "properties": props, "required": sorted(props), "additionalProperties": False}


EVENT_DATA: dict[str, dict[str, Any]] = {
    "session.created": _data(
        instruction={"type": "string"},
        landmarks={"type": "array", "items": {"type": "string"}},
        experiences={
            "type": "array",
            "items": _data(
                id={"type": "string"},
                landmarks={"type": "array", "items": {"type": "string"}},
                similarity={"type": "number"},
            ),
        },
        config={"type": "object"},
        environment_id=_NULLABLE_STR,
        external_id=_NULLABLE_STR,
    ),
    "step.decided": _data(
        step_index={"type": "integer", "minimum": 0},
        viewpoint_id={"type": "string"},
        thinking={"type": "string"},
        planning={"type": "string"},
        action=_ACTION,
        done={"type": "boolean"},
    ),
    "session.stopped": _data(
        reason={"enum": ["stop", "max_steps", "finished"]}, steps={"type": "integer", "minimum": 0}
    ),
    "session.finished": _data(
        metrics=_METRICS, reflection_job_id=_NULLABLE_STR, feedback={"type": ["object", "null"]}
    ),
    "reflection.started": _data(job_id={"type": "string"}, attempt={"type": "integer", "minimum": 1}),
    "reflection.done": _data(
        job_id={"type": "string"},
        attempt={"type": "integer", "minimum": 1},
        experience_ids={"type": "array", "items": {"type": "string"}},
    ),
    "reflection.failed": _data(
        job_id={"type": "string"}, attempts={"type": "integer", "minimum": 0}, error=_NULLABLE_STR
    ),
    "experience.created": _data(
        experience_id={"type": "string"},
        landmarks={"type": "array", "items": {"type": "string"}},
        revised_step={"type": ["integer", "null"]},
    ),
}
EVENT_MESSAGE: dict[str, Any] = {
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 1},
        "type": {"enum": sorted(EVENT_DATA)},
        "session_id": {"type": "string", "minLength": 1},
        "ts": {"type": "string", "format": "date-time"},
        "data": {"type": "object"},
        "id": {"type": "integer", "minimum": 1},
        "fleet_id": {"type": "string", "minLength": 1},
    },
    "required": ["seq", "type", "session_id", "ts", "data", "id"],
    "additionalProperties": False,
    "allOf": [
        {"if": {"properties": {"type": {"const": t}}}, "then": {"properties": {"data": schema}}}
        for t, schema in EVENT_DATA.items()
    ],
}

FORMATS = FormatChecker()


@FORMATS.checks("date-time", raises=ValueError)
def _is_datetime(value: object) -> bool:
    """RFC 3339 with a time zone (jsonschema's own check needs a package this project does not install)."""
    if not isinstance(value, str):
        return True
    if not re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)", value):
        raise ValueError(f"{value!r} is not an RFC 3339 date-time with a time zone")
    datetime.fromisoformat(value)
    return True


# -- the Markdown ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Block:
    """One fenced code block: where it starts (1-based line of the fence), its info string, its text, and the
    marker comment on the nearest non-blank line before it (None when that line is not a marker)."""

    line: int
    info: str
    text: str
    marker: str | None
    marker_line: int | None

    @property
    def is_json(self) -> bool:
        if self.info in JSON_INFOS:
            return True
        if self.info or not self.text.lstrip().startswith(("{", "[")):
            return False
        try:
            json.loads(self.text)
        except ValueError:
            return False
        return True

    @property
    def lines(self) -> bool:
        return self.info in ("jsonl", "ndjson")

    def label(self) -> str:
        return f"docs/contract.md:{self.line} ({self.marker or 'unmarked'})"


MARKER_LIKE = re.compile(r"^\s*<!--\s*(example|not-an-api-body)\b")
MARKER = re.compile(
    r"^\s*<!--\s*(?:example:\s*(?P<method>GET|POST|PUT|PATCH|DELETE)\s+(?P<path>/\S*)\s+"
    r"(?:(?P<request>request)|response\s+(?P<status>[1-5]\d\d))"
    r"|not-an-api-body:\s*(?P<kind>event|error))\s*-->\s*$"
)
FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})(?P<info>[^`]*)$")


def fenced_blocks(markdown: str) -> list[Block]:
    blocks: list[Block] = []
    lines = markdown.splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if match is None:
            i += 1
            continue
        fence = match["fence"]
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        j = start - 1
        while j >= 0 and not lines[j].strip():
            j -= 1
        marker = lines[j].strip() if j >= 0 and MARKER_LIKE.match(lines[j]) else None
        blocks.append(
            Block(
                line=start + 1,
                info=(match["info"].strip().split() or [""])[0].lower(),
                text="\n".join(body),
                marker=marker,
                marker_line=j + 1 if marker else None,
            )
        )
        i += 1
    return blocks


def marker_lines(markdown: str) -> list[int]:
    """1-based lines of every marker comment (attached or not)."""
    return [n for n, line in enumerate(markdown.splitlines(), start=1) if MARKER_LIKE.match(line)]


# -- the checker ----------------------------------------------------------------------------------------


def _strict(node: Any) -> Any:
    """A copy of an OpenAPI document whose object schemas refuse properties they do not name."""
    if isinstance(node, list):
        return [_strict(x) for x in node]
    if not isinstance(node, dict):
        return node
    out = {k: _strict(v) for k, v in node.items()}
    if isinstance(out.get("properties"), dict) and "additionalProperties" not in out:
        out["unevaluatedProperties"] = False
    return out


def _pointer(*parts: str) -> str:
    return "#/" + "/".join(p.replace("~", "~0").replace("/", "~1") for p in parts)


def _where(error: Any) -> str:
    path = "/".join(str(p) for p in error.absolute_path)
    return f"at /{path}" if path else "at the top level"


class ContractChecker:
    """Checks marked JSON examples against an OpenAPI 3.1 document (and the error and event shapes)."""

    def __init__(self, openapi: dict[str, Any]) -> None:
        self.openapi = openapi
        self.document = _strict(copy.deepcopy(openapi))
        resource = Resource.from_contents(self.document, default_specification=DRAFT202012)
        self.registry: Registry = Registry().with_resource(OPENAPI_URI, resource)

    def _validate(self, instance: Any, schema: dict[str, Any], what: str) -> list[str]:
        validator = Draft202012Validator(schema, registry=self.registry, format_checker=FORMATS)
        errors = sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))
        return [f"{what}: {e.message} ({_where(e)})" for e in errors[:5]]

    def _ref(self, *parts: str) -> dict[str, Any]:
        return {"$ref": OPENAPI_URI + _pointer(*parts)}

    def _component(self, name: str) -> dict[str, Any]:
        return self._ref("components", "schemas", name)

    def check_block(self, block: Block) -> list[str]:
        """Problems with one JSON block (an empty list when it is marked and valid)."""
        where = block.label()
        if block.marker is None:
            return [
                f"{where}: a JSON block without a marker; put `<!-- example: METHOD /path request -->`, "
                "`<!-- example: METHOD /path response STATUS -->` or `<!-- not-an-api-body: event|error -->` "
                "on the line before it"
            ]
        match = MARKER.match(block.marker)
        if match is None:
            return [f"{where}: cannot read the marker {block.marker!r}"]
        try:
            values = [json.loads(x) for x in block.text.splitlines() if x.strip()] if block.lines else None
            value = None if block.lines else json.loads(block.text)
        except ValueError as exc:
            return [f"{where}: not valid JSON{' Lines' if block.lines else ''}: {exc}"]
        if match["kind"] == "event":
            return self._events(where, values if block.lines else [value])
        if match["kind"] == "error":
            items = values if block.lines else [value]
            return [p for item in items for p in self._validate(item, ERROR_BODY, where)]
        method, path = match["method"], match["path"]
        operation = self.openapi["paths"].get(path, {}).get(method.lower())
        if operation is None:
            return [f"{where}: {method} {path} is not an operation of openapi/openapi.json"]
        content_type = JSONL if block.lines else JSON
        if match["request"]:
            if "requestBody" not in operation:
                return [f"{where}: {method} {path} takes no request body"]
            parts = ["paths", path, method.lower(), "requestBody", "content", content_type]
            content = operation["requestBody"].get("content", {})
            return self._body(where, method, path, content, content_type, parts, block, value, values)
        status = int(match["status"])
        if status >= 400:
            items = values if block.lines else [value]
            problems = [p for item in items for p in self._validate(item, ERROR_BODY, where)]
            for item in items:
                code = item.get("error") if isinstance(item, dict) else None
                if code in ERROR_STATUS and ERROR_STATUS[code] != status:
                    problems.append(f"{where}: {code} is sent with status {ERROR_STATUS[code]}, not {status}")
            return problems
        response = operation["responses"].get(str(status))
        if response is None:
            documented = ", ".join(sorted(operation["responses"]))
            return [f"{where}: {method} {path} documents no {status} response (it documents {documented})"]
        parts = ["paths", path, method.lower(), "responses", str(status), "content", content_type]
        return self._body(
            where, method, path, response.get("content", {}), content_type, parts, block, value, values
        )

    def _body(
        self,
        where: str,
        method: str,
        path: str,
        content: dict[str, Any],
        content_type: str,
        parts: list[str],
        block: Block,
        value: Any,
        values: list[Any] | None,
    ) -> list[str]:
        if content_type not in content:
            return [
                f"{where}: {method} {path} has no {content_type} body here (it has {sorted(content) or 'none'})"
            ]
        has_schema = "schema" in content[content_type]
        if values is None:
            if not has_schema:
                return [
                    f"{where}: openapi.json gives no schema for this body, so the example cannot be checked"
                ]
            return self._validate(value, self._ref(*parts, "schema"), where)
        problems = self._validate(block.text, self._ref(*parts, "schema"), where) if has_schema else []
        line_schema = JSONL_LINE_SCHEMA.get((method, path))
        if line_schema is None:
            return [*problems, f"{where}: no line schema is known for JSON Lines of {method} {path}"]
        if not values:
            problems.append(f"{where}: a JSON Lines example with no lines")
        for n, item in enumerate(values, start=1):
            problems += self._validate(item, self._component(line_schema), f"{where} line {n}")
        return problems

    def _events(self, where: str, messages: list[Any]) -> list[str]:
        problems: list[str] = []
        last: dict[str, int] = {}
        for n, message in enumerate(messages, start=1):
            found = self._validate(message, EVENT_MESSAGE, f"{where} message {n}")
            problems += found
            if found or len(messages) == 1:
                continue
            sid, seq = message["session_id"], message["seq"]
            if sid in last and seq != last[sid] + 1:
                problems.append(f"{where} message {n}: seq {seq} does not follow {last[sid]} in its session")
            last[sid] = seq
        return problems

    def check(self, markdown: str) -> list[str]:
        """Every problem of a whole Markdown document: unmarked or invalid blocks, and orphan markers."""
        problems: list[str] = []
        attached: set[int] = set()
        for block in fenced_blocks(markdown):
            if block.marker_line is not None:
                attached.add(block.marker_line)
                if not block.is_json:
                    problems.append(
                        f"{block.label()}: a marker on a block that is not JSON ({block.info or 'no info'})"
                    )
                    continue
            if block.is_json:
                problems += self.check_block(block)
        for n in marker_lines(markdown):
            if n not in attached:
                problems.append(f"docs/contract.md:{n}: a marker that is not right before a JSON block")
        return problems


# -- fixtures and helpers -------------------------------------------------------------------------------


@cache
def openapi() -> dict[str, Any]:
    return json.loads(OPENAPI.read_text(encoding="utf-8"))


@cache
def contract_text() -> str:
    return CONTRACT.read_text(encoding="utf-8") if CONTRACT.is_file() else ""


@pytest.fixture(scope="module")
def checker() -> ContractChecker:
    return ContractChecker(openapi())


def json_blocks() -> list[Block]:
    return [b for b in fenced_blocks(contract_text()) if b.is_json or b.marker is not None]


def module_defining(marker: str) -> ModuleType:
    """The module under app/ whose source contains `marker` (the code is being reorganised: find, don't guess)."""
    for path in sorted((REPO / "app").rglob("*.py")):
        if marker in path.read_text(encoding="utf-8"):
            return importlib.import_module(".".join(path.relative_to(REPO).with_suffix("").parts))
    raise AssertionError(f"no module under app/ contains {marker!r}")


def mentions(text: str) -> set[tuple[str, str]]:
    """Every `METHOD /path` written in the text (query strings and trailing punctuation dropped)."""
    found = re.findall(r"\b(GET|POST|PUT|PATCH|DELETE|WS)\s+`?(/[A-Za-z0-9_{}.:/-]*)", text)
    return {(m, p.rstrip(".,:")) for m, p in found}


def app_routes() -> list[tuple[str, str]]:
    """(kind, path) of every route of the real app, kind "WS" or "HTTP"; walks included routers (FastAPI wraps
    them since 0.16x) and mounts."""
    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings(_env_file=None))  # type: ignore[call-arg]
    found: list[tuple[str, str]] = []

    def walk(routes: list[Any], prefix: str) -> None:
        for route in routes:
            if hasattr(route, "original_router"):
                walk(route.original_router.routes, prefix + getattr(route.include_context, "prefix", ""))
            elif type(route).__name__.endswith("WebSocketRoute"):
                found.append(("WS", prefix + route.path))
            elif hasattr(route, "routes") and hasattr(route, "path"):
                walk(route.routes, prefix + route.path)
            elif hasattr(route, "path"):
                found.append(("HTTP", prefix + route.path))

    walk(app.routes, "")
    return found


def websocket_paths() -> list[str]:
    return sorted(p for kind, p in app_routes() if kind == "WS")


# -- the examples ---------------------------------------------------------------------------------------


def test_contract_has_examples_of_every_kind() -> None:
    assert CONTRACT.is_file(), "docs/contract.md is missing"
    markers = [MARKER.match(b.marker or "") for b in json_blocks()]
    kinds = {
        ("request" if m["request"] else "response") if m and m["method"] else (m["kind"] if m else None)
        for m in markers
    }
    assert {"request", "response", "event", "error"} <= kinds, kinds
    assert len(markers) >= 40, f"only {len(markers)} marked examples in docs/contract.md"


@pytest.mark.parametrize("block", json_blocks(), ids=lambda b: f"line{b.line}")
def test_example_matches_openapi(block: Block, checker: ContractChecker) -> None:
    problems = checker.check_block(block)
    assert not problems, "\n".join(problems)


def test_no_orphan_or_misplaced_markers(checker: ContractChecker) -> None:
    problems = [p for p in checker.check(contract_text()) if "marker" in p and "without a marker" not in p]
    assert not problems, "\n".join(problems)


def test_checker_rejects_wrong_examples(checker: ContractChecker) -> None:
    """The checks can fail: each of these documents holds one deliberate mistake."""
    cases = {
        "wrong type": (
            "<!-- example: POST /v1/sessions/{session_id}/steps request -->\n```json\n"
            '{"step_index": "0", "observation": {"viewpoint_id": "vp0"}}\n```\n',
            "'0' is not of type 'integer'",
        ),
        "misspelt field": (
            '<!-- example: GET /healthz response 200 -->\n```json\n{"status": "ok"}\n```\n'
            '<!-- example: POST /v1/experiences/search response 200 -->\n```json\n[{"similarity": 0.5, '
            '"experiance": {}}]\n```\n',
            "Unevaluated properties are not allowed ('experiance' was unexpected)",
        ),
        "missing field": (
            '<!-- example: POST /v1/sessions response 201 -->\n```json\n{"id": "ses_1"}\n```\n',
            "'status' is a required property",
        ),
        "unknown operation": (
            '<!-- example: POST /v1/session request -->\n```json\n{"instruction": "go"}\n```\n',
            "POST /v1/session is not an operation",
        ),
        "undocumented status": (
            '<!-- example: GET /healthz response 201 -->\n```json\n{"status": "ok"}\n```\n',
            "documents no 201 response",
        ),
        "unmarked block": (
            'Some text.\n\n```json\n{"instruction": "go"}\n```\n',
            "a JSON block without a marker",
        ),
        "orphan marker": (
            "<!-- example: GET /healthz response 200 -->\n\nText, no block.\n",
            "not right before",
        ),
        "error with the wrong status": (
            "<!-- example: POST /v1/sessions response 404 -->\n```json\n"
            '{"error": "Forbidden", "detail": "No."}\n```\n',
            "Forbidden is sent with status 403, not 404",
        ),
        "error with an unknown code": (
            '<!-- not-an-api-body: error -->\n```json\n{"error": "Oops", "detail": "No."}\n```\n',
            "'Oops' is not one of",
        ),
        "event of an unknown type": (
            '<!-- not-an-api-body: event -->\n```json\n{"seq": 1, "type": "session.paused", "session_id": "s", '
            '"ts": "2026-01-01T00:00:00+00:00", "data": {}, "id": 1}\n```\n',
            "'session.paused' is not one of",
        ),
        "event stream with a gap": (
            "<!-- not-an-api-body: event -->\n```jsonl\n"
            '{"seq": 1, "type": "reflection.started", "session_id": "s", "ts": "2026-01-01T00:00:00Z", '
            '"data": {"job_id": "j", "attempt": 1}, "id": 1}\n'
            '{"seq": 3, "type": "reflection.started", "session_id": "s", "ts": "2026-01-01T00:00:00Z", '
            '"data": {"job_id": "j", "attempt": 2}, "id": 2}\n```\n',
            "seq 3 does not follow 1",
        ),
        "bad date-time": (
            '<!-- not-an-api-body: event -->\n```json\n{"seq": 1, "type": "reflection.started", "session_id": '
            '"s", "ts": "yesterday", "data": {"job_id": "j", "attempt": 1}, "id": 1}\n```\n',
            "is not a 'date-time'",
        ),
        "not JSON": (
            '<!-- example: GET /healthz response 200 -->\n```json\n{"status": ok}\n```\n',
            "not valid JSON",
        ),
    }
    for name, (markdown, expected) in cases.items():
        problems = checker.check(markdown)
        assert any(expected in p for p in problems), f"{name}: {expected!r} not in {problems}"
    good = '<!-- example: GET /healthz response 200 -->\n```json\n{"status": "ok"}\n```\n'
    assert checker.check(good) == []


# -- coverage of the contract ---------------------------------------------------------------------------


def test_every_openapi_operation_is_documented() -> None:
    text = contract_text()
    missing = []
    for path, item in openapi()["paths"].items():
        for method in HTTP_METHODS:
            if method in item and not re.search(
                rf"\b{method.upper()}\s+`?{re.escape(path)}(?![\w/{{}}-])", text
            ):
                missing.append(f"{method.upper()} {path}")
    assert not missing, "docs/contract.md does not mention: " + ", ".join(missing)


def test_every_websocket_route_is_documented() -> None:
    routes = app_routes()
    http = {p for kind, p in routes if kind == "HTTP"}
    assert set(openapi()["paths"]) <= http, (
        "the route walk misses HTTP routes, so it cannot be trusted for WS"
    )
    paths = sorted(p for kind, p in routes if kind == "WS")
    assert "/v1/events" in paths and "/v1/sessions/{session_id}/events" in paths, paths
    text = contract_text()
    missing = [p for p in paths if not re.search(rf"\bWS\s+`?{re.escape(p)}(?![\w/{{}}-])", text)]
    assert not missing, "docs/contract.md does not mention: " + ", ".join(f"WS {p}" for p in missing)


def test_every_documented_operation_exists() -> None:
    """A `METHOD /path` in the prose (templated or with real ids) names a real route."""
    routes = [(m.upper(), p) for p, item in openapi()["paths"].items() for m in item if m in HTTP_METHODS]
    routes += [("WS", p) for p in websocket_paths()]
    patterns = [(m, re.compile(re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(p)))) for m, p in routes]

    def unknown_in(text: str) -> list[str]:
        found = mentions(text)
        return sorted(
            f"{m} {p}" for m, p in found if not any(m == rm and rx.fullmatch(p) for rm, rx in patterns)
        )

    sample = (
        "`GET /v1/sesions/{session_id}`, GET /v1/jobs/job_1?wait_s=3, WS /v1/events, DELETE /v1/sessions."
    )
    assert unknown_in(sample) == ["DELETE /v1/sessions", "GET /v1/sesions/{session_id}"]
    unknown = unknown_in(contract_text())
    assert not unknown, "docs/contract.md names routes the server does not have: " + ", ".join(unknown)


def test_event_message_shape_matches_the_code() -> None:
    service = module_defining("def to_message(")
    assert set(service.EVENT_TYPES) == set(EVENT_DATA), "event types in the code and in this test differ"
    row = SimpleNamespace(
        id=41,
        seq=3,
        type="reflection.started",
        session_id="ses_0123456789abcdef0123",
        ts=datetime(2026, 12, 15, 4, 31, 29, 6979, tzinfo=UTC),
        data={"job_id": "job_0123456789abcdef0123", "attempt": 1},
        fleet_id="default",
    )
    message = service.to_message(row)
    assert set(message) == set(EVENT_MESSAGE["properties"])
    assert message["ts"] == "2026-12-15T04:31:29.006979+00:00" and message["id"] == 41 and message["seq"] == 3
    assert list(Draft202012Validator(EVENT_MESSAGE, format_checker=FORMATS).iter_errors(message)) == []
    text = contract_text()
    undocumented = [t for t in service.EVENT_TYPES if f"`{t}`" not in text]
    assert not undocumented, f"docs/contract.md does not describe the event types {undocumented}"


def test_error_codes_match_the_code() -> None:
    importlib.import_module("app.main")  # every module that defines an error class is loaded
    errors = module_defining("class ServiceError(")
    found: dict[str, int] = {}
    todo = [errors.ServiceError]
    while todo:
        cls = todo.pop()
        found[cls.code] = cls.status_code
        todo += cls.__subclasses__()
    wrong = {code: status for code, status in found.items() if ERROR_STATUS.get(code) != status}
    assert not wrong, f"error codes whose status this test does not know: {wrong}"
    text = contract_text()
    undocumented = sorted(code for code in found if f"`{code}`" not in text)
    assert not undocumented, f"docs/contract.md does not list the error codes {undocumented}"


@pytest.mark.xfail(
    strict=True,
    reason="openapi/openapi.json documents FastAPI's default 422 body (HTTPValidationError, detail as a list) "
    'and no other error status, but the server answers every error with {"error", "detail"}: reported, '
    "to be fixed in the schema generation, not in the docs",
)
def test_openapi_documents_the_error_body(checker: ContractChecker) -> None:
    """The 422 examples (real server answers) fit what openapi.json documents for 422."""
    problems = []
    for block in json_blocks():
        match = MARKER.match(block.marker or "")
        if not match or match["status"] != "422":
            continue
        parts = [
            "paths",
            match["path"],
            match["method"].lower(),
            "responses",
            "422",
            "content",
            JSON,
            "schema",
        ]
        problems += checker._validate(json.loads(block.text), checker._ref(*parts), block.label())
    assert not problems, "\n".join(problems)
