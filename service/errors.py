"""Errors of the service and how every error becomes an HTTP response.

Each response body is an `api.schemas.Problem`: `detail` names the problem, `code` classifies it.
What core rejects (`shellpga.core.errors`) is the client's input: MeshError, ParameterError,
MarkerError, SequenceError, ModelFileError -> 422, SolverError -> 422 ("solver error: ..."; the
input made the solve fail), MeshTooLargeError (a .gz past the decompression limit) -> 413. Unknown
ids -> 404, malformed ids -> 422, oversized bodies -> 413. A full disk (core's StorageFullError:
the atomic writer's, or the store's while an upload is spooled to tmp/) -> 507
insufficient_storage (an OSError of ENOSPC/EDQUOT met elsewhere too, logged as a bug): nothing was written, the previous files are unchanged, the server goes
on serving; the detail names the file but not the server's paths.
Anything else is a bug: 500 with a fixed message, the traceback goes to the server log only.
"""

from __future__ import annotations

import errno
import functools
import json
import logging
import os
import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from shellpga.api.schemas import Problem
from shellpga.core import is_storage_full
from shellpga.core.errors import (
    MarkerError,
    MeshError,
    MeshTooLargeError,
    ModelFileError,
    ModelVersionError,
    ParameterError,
    SequenceError,
    ShellPGAError,
    SolverError,
    StorageFullError,
)
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from .db import is_database_busy

log = logging.getLogger("shellpga.service")

#: What a write is told when another writer held the database's lock past the busy timeout.
DATABASE_BUSY = "the database is locked by another writer; nothing was changed: retry"


class ServiceError(Exception):
    """An error with an HTTP status; the message is sent to the client as it is."""

    status = 500
    code = "internal_error"

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.detail = detail
        self.headers = headers


class BadRequest(ServiceError):
    status, code = 400, "bad_request"


class Unauthorized(ServiceError):
    status, code = 401, "unauthorized"

    def __init__(self, detail: str):
        super().__init__(detail, headers={"WWW-Authenticate": 'Bearer realm="shellpga"'})


class Forbidden(ServiceError):
    status, code = 403, "forbidden"


class NotFound(ServiceError):
    status, code = 404, "not_found"


class NotAcceptable(ServiceError):
    status, code = 406, "not_acceptable"


class Conflict(ServiceError):
    status, code = 409, "conflict"


class PayloadTooLarge(ServiceError):
    status, code = 413, "payload_too_large"


class InvalidInput(ServiceError):
    status, code = 422, "invalid_input"


class InvalidId(ServiceError):
    status, code = 422, "invalid_id"


class NotReady(ServiceError):
    status, code = 503, "not_ready"


class Overloaded(ServiceError):
    """Every solve slot and queue place taken (`admission.SolveAdmission`): retry later."""

    status, code = 503, "overloaded"

    def __init__(self, detail: str, *, retry_after: int):
        super().__init__(detail, headers={"Retry-After": str(retry_after)})
        self.retry_after = retry_after


class ShuttingDown(ServiceError):
    """The server is shutting down: the call (a stream's next frame) was not started."""

    status, code = 503, "shutting_down"


class InsufficientStorage(ServiceError):
    status, code = 507, "insufficient_storage"


class InsecureConfiguration(Exception):
    """The server would be reachable from other machines without API keys: it refuses to start."""


#: core's error classes, most specific first: (class, status, code).
CORE_ERRORS: tuple[tuple[type[ShellPGAError], int, str], ...] = (
    (StorageFullError, 507, "insufficient_storage"),
    (MeshTooLargeError, 413, "payload_too_large"),
    (SolverError, 422, "solver_error"),
    (ModelVersionError, 422, "model_version_error"),
    (ModelFileError, 422, "model_file_error"),
    (MeshError, 422, "mesh_error"),
    (ParameterError, 422, "parameter_error"),
    (MarkerError, 422, "marker_error"),
    (SequenceError, 422, "sequence_error"),
    (ShellPGAError, 422, "invalid_input"),
)

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    503: "not_ready",
    507: "insufficient_storage",
}


def problem(status: int, detail: str, code: str, errors=None, headers=None) -> JSONResponse:
    body = Problem(detail=detail, code=code, errors=errors).model_dump(exclude_none=True)
    return JSONResponse(body, status_code=status, headers=headers)


def storage_full_detail(exc: OSError) -> str:
    """The 507 detail of a full disk: the file's name, not where the server keeps it."""
    name = os.path.basename(os.fspath(exc.filename)) if exc.filename else None
    reason = exc.strerror or os.strerror(exc.errno or errno.ENOSPC)
    return (
        f"insufficient storage: the server's disk is full ({reason}); "
        f"{name or 'the file'} was not written and nothing was changed; try again once space "
        "is freed"
    )


def core_error_status(exc: ShellPGAError) -> tuple[int, str, str]:
    """(status, code, detail) of an error raised by shellpga.core."""
    for cls, status, code in CORE_ERRORS:
        if isinstance(exc, cls):
            if cls is StorageFullError:
                return status, code, storage_full_detail(exc)
            detail = str(exc) or type(exc).__name__
            if cls is SolverError:
                detail = f"solver error: {detail}"
            return status, code, detail
    return 422, "invalid_input", str(exc)  # pragma: no cover (ShellPGAError is last above)


#: FastAPI's detail when it cannot read a body (`fastapi.routing`: anything but a JSON decode error).
_FASTAPI_BODY_ERROR = "There was an error parsing the body"


_METHODS = ("DELETE", "GET", "HEAD", "PATCH", "POST", "PUT")


@functools.cache
def _template_regex(template: str) -> re.Pattern:
    """An OpenAPI path template ("/v1/models/{model_id}") as a regex of the paths it names."""
    parts = re.split(r"(\{[^}]+\})", template)
    return re.compile("".join("[^/]+" if p.startswith("{") else re.escape(p) for p in parts))


def allowed_methods(request: Request) -> list[str]:
    """The methods the app serves on the request's path: the Allow header of a 405 (Starlette's
    names only the first route that matched the path, e.g. POST alone for GET + POST).

    For a path of the OpenAPI document: the methods documented for the most specific template
    that names it (fewest parameters: `/v1/models/upload` before `/v1/models/{model_id}`, as the
    router dispatches), so Allow never advertises what the document does not. Elsewhere (the
    viewer, the docs pages) each method is tried against the routing table."""
    path = request.url.path
    templates = [
        (template.count("{"), template, operations)
        for template, operations in request.app.openapi().get("paths", {}).items()
        if _template_regex(template).fullmatch(path)
    ]
    if templates:
        fewest = min(n for n, _, _ in templates)
        documented = {m.upper() for n, _, ops in templates if n == fewest for m in ops}
        return [method for method in _METHODS if method in documented]
    routes = request.app.router.routes
    return [
        method
        for method in _METHODS
        if any(r.matches({**request.scope, "method": method})[0] is Match.FULL for r in routes)
    ]


def problem_validation_responses(document: dict) -> dict:
    """The OpenAPI `document` with every 422 response described as the `Problem` body the
    server sends (FastAPI documents its own HTTPValidationError for routes that do not list 422),
    and the unused HTTPValidationError and ValidationError schemas dropped."""
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for operations in document.get("paths", {}).values():
        for operation in operations.values():
            response = operation.get("responses", {}).get("422")
            if response is None:
                continue
            content = response.setdefault("content", {}).setdefault("application/json", {})
            if content.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
                content["schema"] = problem_ref
                response["description"] = (
                    "Invalid input: a malformed id, parameter or body; the message names it"
                )
    schemas = document.get("components", {}).get("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):  # the first refers to the second
        others = {k: v for k, v in schemas.items() if k != name}
        text = json.dumps([document.get("paths", {}), others])
        if name in schemas and f'/schemas/{name}"' not in text:
            del schemas[name]
    return document


def _loc(loc) -> str:
    return ".".join(str(part) for part in loc)


def install(app: FastAPI) -> None:
    """Register the exception handlers on `app`."""

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError):
        return problem(exc.status, exc.detail, exc.code, headers=exc.headers)

    @app.exception_handler(ShellPGAError)
    async def _core(request: Request, exc: ShellPGAError):
        status, code, detail = core_error_status(exc)
        return problem(status, detail, code)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = []
        for e in exc.errors():
            message = str(e.get("msg", "invalid"))
            ctx = e.get("ctx") or {}
            if e.get("type") == "json_invalid" and ctx.get("error"):
                message = f"invalid JSON: {ctx['error']}"
            elif e.get("type") == "extra_forbidden":
                message = "unknown field"
            errors.append({"loc": _loc(e.get("loc", ())), "message": message})
        detail = "; ".join(f"{e['loc']}: {e['message']}" for e in errors) or "invalid request"
        return problem(422, detail, "validation_error", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        headers = getattr(exc, "headers", None)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no such resource: {request.url.path}"
        if exc.status_code == 405:
            allowed = allowed_methods(request)
            detail = f"method {request.method} not allowed on {request.url.path}; allowed: " + (
                ", ".join(allowed) or "none"
            )
            headers = {**(headers or {}), "Allow": ", ".join(allowed)}
        if exc.status_code == 400:
            # FastAPI's or Starlette's answer to a body it cannot decode at all (JSON that is not
            # UTF-8, a broken multipart body): a 422 like every other invalid body
            message = "the body cannot be decoded (not UTF-8 JSON, or a malformed form)"
            if detail != _FASTAPI_BODY_ERROR:
                message += f": {detail}"
            return problem(422, message, "validation_error", [{"loc": "body", "message": message}])
        return problem(
            exc.status_code, detail, _HTTP_CODES.get(exc.status_code, "http_error"), headers=headers
        )

    @app.exception_handler(OperationalError)
    async def _database(request: Request, exc: OperationalError):
        if is_database_busy(exc):  # another writer held the lock past the busy timeout
            seconds = request.app.state.services.settings.db_busy_seconds
            detail = f"{DATABASE_BUSY} (waited {seconds:g} s)"
            return problem(503, detail, "database_busy", headers={"Retry-After": "1"})
        return await _internal(request, exc)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        # Starlette re-raises after this response is sent, and uvicorn logs the traceback.
        if is_storage_full(exc):  # a full disk met outside the store's writers: still a 507
            return problem(507, storage_full_detail(exc), "insufficient_storage")
        return problem(
            500, "internal server error (the server log has the details)", "internal_error"
        )


def problem_responses(*statuses: int) -> dict:
    """OpenAPI `responses=` entries documenting `Problem` bodies for these statuses."""
    words = {
        400: "Bad request",
        401: "Missing or invalid API key",
        403: "The API key lacks the scope",
        404: "Unknown id",
        406: "No acceptable representation",
        409: "Conflict with the resource's state",
        413: "Request body too large, or compressed files that expand past the limit",
        422: "Invalid input: a malformed id, parameter or body (JSON that cannot be parsed "
        "included); the message names the problem",
        503: "Not ready, the database locked by another writer (code database_busy), or every "
        "solve slot taken (code overloaded); the last two with Retry-After",
        507: "Insufficient storage: the server's disk is full; nothing was written",
    }
    return {s: {"model": Problem, "description": words.get(s, "Error")} for s in statuses}
