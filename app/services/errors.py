"""The errors a service raises: each says its HTTP status and code, so the API maps them in one handler."""

from __future__ import annotations

from typing import Any


class ServiceError(Exception):
    """Base of every error the API reports; subclasses set the status and the code."""

    status_code = 400
    code = "BadRequest"

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = headers

    def body(self) -> dict[str, str]:
        return {"error": self.code, "detail": self.detail}


class Unauthorized(ServiceError):
    status_code = 401
    code = "Unauthorized"

    def __init__(self, detail: str) -> None:
        super().__init__(detail, headers={"WWW-Authenticate": "Bearer"})


class Forbidden(ServiceError):
    status_code = 403
    code = "Forbidden"


class NotFound(ServiceError):
    status_code = 404
    code = "NotFound"


class Conflict(ServiceError):
    status_code = 409
    code = "Conflict"


class StepOutOfOrder(Conflict):
    code = "StepOutOfOrder"


class SessionNotActive(Conflict):
    code = "SessionNotActive"


class AlreadyFinished(Conflict):
    code = "AlreadyFinished"


class VersionMismatch(Conflict):
    code = "VersionMismatch"


class PayloadTooLarge(ServiceError):
    status_code = 413
    code = "PayloadTooLarge"


class Invalid(ServiceError):
    status_code = 422
    code = "ValidationError"


class PolicyUnavailable(Invalid):
    code = "PolicyUnavailable"


class Unavailable(ServiceError):
    status_code = 503
    code = "Unavailable"


def sentence(text: str) -> str:
    """`text` as a sentence: capitalised, ending with a full stop."""
    text = text.strip() or "The request failed"
    text = text[0].upper() + text[1:]
    return text if text.endswith((".", "!", "?")) else text + "."


def validation_sentence(errors: list[Any]) -> str:
    """A human sentence for pydantic/FastAPI validation errors (the first one, and how many more)."""
    if not errors:
        return "The request is not valid."
    first = errors[0]
    loc = [str(p) for p in first.get("loc", ()) if p not in ("body", "query", "path")]
    where = ".".join(loc) or "request"
    msg = str(first.get("msg", "is not valid")).removeprefix("Value error, ")
    more = f" ({len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{where}: {msg}{more}."


class QuotaExceeded(Conflict):
    """A fleet is at one of its storage quotas (sessions, environments, experiences, bytes)."""

    code = "QuotaExceeded"
