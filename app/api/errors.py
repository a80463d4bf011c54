"""One error base class and one handler: every failure is `{"error": "<Code>", "detail": "<sentence>"}`."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.core.ports import StoreUnavailable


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


def error_response(
    status_code: int, code: str, detail: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status_code, headers=headers)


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


_HTTP_CODES = {
    400: "BadRequest",
    401: "Unauthorized",
    403: "Forbidden",
    404: "NotFound",
    405: "MethodNotAllowed",
    409: "Conflict",
    413: "PayloadTooLarge",
    415: "UnsupportedMediaType",
    422: "ValidationError",
    503: "Unavailable",
}


def install_error_handlers(app: FastAPI) -> None:
    """Register the single mapping from exceptions to the error body."""

    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status_code, exc.code, exc.detail, exc.headers)

    @app.exception_handler(StoreUnavailable)
    async def _store_unavailable(_request: Request, exc: StoreUnavailable) -> JSONResponse:
        return error_response(
            503,
            "Unavailable",
            sentence(f"{exc}; nothing was changed, retry shortly"),
            {"Retry-After": "2"},
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "ValidationError", validation_sentence(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "Error")
        detail = exc.detail if isinstance(exc.detail, str) and exc.detail.endswith(".") else f"{exc.detail}."
        if exc.status_code == 404 and exc.detail == "Not Found":
            detail = "No such endpoint."
        return error_response(exc.status_code, code, detail, getattr(exc, "headers", None))
