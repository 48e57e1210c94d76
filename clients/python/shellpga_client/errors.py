"""Typed exceptions for the server's errors, whichever protocol carried them.

REST answers every error with JSON `{"detail", "code"}` (and, for a request that failed
validation, `errors`: per-field problems); a fit stream over WebSocket answers a bad frame with
`{"error", "code"}`; gRPC ends a call with a status code and a message. All three become one
`ShellPGAError` subclass carrying the server's message (`str(exc)`, `exc.detail`), its stable
`code` and, where there is one, the HTTP `status` or the gRPC status name.
"""

from __future__ import annotations

from typing import Any


class ShellPGAError(Exception):
    """Base of every error the client raises for a refusal or failure of the server."""

    def __init__(
        self,
        detail: str,
        code: str = "error",
        status: int | None = None,
        errors: list[dict[str, Any]] | None = None,
        grpc_status: str | None = None,
    ):
        super().__init__(detail)
        self.detail = detail
        self.code = code
        self.status = status
        self.errors = errors or []
        self.grpc_status = grpc_status

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.detail!r}, code={self.code!r}, status={self.status})"


class InvalidInput(ShellPGAError):
    """The request was refused as it stands (HTTP 400/422, gRPC INVALID_ARGUMENT): a bad mesh,
    parameter, marker frame, id or model file; `detail` names it."""


class Unauthorized(ShellPGAError):
    """A key is needed and was missing or unknown (HTTP 401, gRPC UNAUTHENTICATED)."""


class Forbidden(ShellPGAError):
    """The key lacks the scope the call needs (HTTP 403, gRPC PERMISSION_DENIED)."""


class NotFound(ShellPGAError):
    """No such dataset, model, job, fit session or frame (HTTP 404, gRPC NOT_FOUND)."""


class Conflict(ShellPGAError):
    """The resource is not in a state that allows the call (HTTP 409, gRPC FAILED_PRECONDITION),
    e.g. deleting a model that fit sessions refer to, or an ambiguous model name."""


class TooLarge(ShellPGAError):
    """A body, file or message over the server's limits (HTTP 413, gRPC RESOURCE_EXHAUSTED)."""


class NotAcceptable(ShellPGAError):
    """The server cannot send the asked-for representation (HTTP 406)."""


class ServerError(ShellPGAError):
    """The server failed (HTTP 5xx, gRPC INTERNAL/UNKNOWN), or is not ready (503)."""


class Unavailable(ServerError):
    """The server could not be reached, or went away mid-call (connection refused, reset,
    gRPC UNAVAILABLE)."""


class Overloaded(Unavailable):
    """Every solve slot of the server is taken (HTTP 503 or gRPC UNAVAILABLE, code overloaded):
    the request was not started. `retry_after`: the seconds the server suggests waiting (its
    Retry-After), or None. The clients retry such calls `overload_retries` times themselves."""

    def __init__(self, *args, retry_after: float | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.retry_after = retry_after


class JobFailed(ShellPGAError):
    """A job the client waited for ended failed or cancelled; `job` is its last state."""

    def __init__(self, detail: str, job: Any = None, code: str = "job_failed"):
        super().__init__(detail, code=code)
        self.job = job


class Timeout(ShellPGAError):
    """The client gave up waiting (a job, a reply) after its timeout."""


_BY_STATUS: dict[int, type[ShellPGAError]] = {
    400: InvalidInput,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    406: NotAcceptable,
    409: Conflict,
    413: TooLarge,
    415: InvalidInput,
    422: InvalidInput,
}

_BY_CODE: dict[str, type[ShellPGAError]] = {
    "not_found": NotFound,
    "unauthorized": Unauthorized,
    "forbidden": Forbidden,
    "payload_too_large": TooLarge,
    "conflict": Conflict,
    "shutting_down": Unavailable,  # a stream's frame refused while the server drains
}

#: gRPC status names (grpc.StatusCode.X.name) -> exception class.
_BY_GRPC: dict[str, type[ShellPGAError]] = {
    "INVALID_ARGUMENT": InvalidInput,
    "OUT_OF_RANGE": InvalidInput,
    "NOT_FOUND": NotFound,
    "UNAUTHENTICATED": Unauthorized,
    "PERMISSION_DENIED": Forbidden,
    "RESOURCE_EXHAUSTED": TooLarge,
    "FAILED_PRECONDITION": Conflict,
    "ALREADY_EXISTS": Conflict,
    "UNAVAILABLE": Unavailable,
    "DEADLINE_EXCEEDED": Timeout,
}


def error_class(status: int | None = None, code: str | None = None) -> type[ShellPGAError]:
    """The exception class of an HTTP status and/or a problem code."""
    if code == "overloaded":
        return Overloaded
    if status is not None and status in _BY_STATUS:
        return _BY_STATUS[status]
    if status is not None and status >= 500:
        return ServerError
    if code is not None and code in _BY_CODE:
        return _BY_CODE[code]
    if status is not None and 400 <= status < 500:
        return InvalidInput
    return ShellPGAError if code is None else InvalidInput


def _seconds(value: str | None) -> float | None:
    """A Retry-After value in seconds (the delay form; None for a date or nothing)."""
    try:
        return max(float(value), 0.0) if value is not None else None
    except ValueError:
        return None


def from_problem(
    status: int, body: Any, fallback: str = "", retry_after: str | None = None
) -> ShellPGAError:
    """The exception of an HTTP error response: `body` its parsed JSON (or None), `retry_after`
    its Retry-After header (kept on `Overloaded`)."""
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        detail, code = body["detail"], str(body.get("code") or "error")
        errors = body.get("errors") if isinstance(body.get("errors"), list) else None
    else:
        detail = fallback.strip()[:500] or f"HTTP {status}"
        code, errors = "http_error", None
    cls = error_class(status, code)
    if cls is Overloaded:
        return Overloaded(detail, code=code, status=status, retry_after=_seconds(retry_after))
    return cls(detail, code=code, status=status, errors=errors)


def from_frame_error(reply: dict[str, Any]) -> ShellPGAError:
    """The exception of a WebSocket `{"error", "code"}` reply to one frame."""
    code = str(reply.get("code") or "error")
    cls = _BY_CODE.get(code, ServerError if code.startswith("internal") else InvalidInput)
    return cls(str(reply.get("error")), code=code)


def from_grpc(
    status_name: str, message: str, code: str | None = None, retry_after: str | None = None
) -> ShellPGAError:
    """The exception of a gRPC status (its name, e.g. "NOT_FOUND"), details and, when the server
    sent them, the REST error code (else the status name in lower case) and Retry-After."""
    if code == "overloaded":
        return Overloaded(
            message, code=code, grpc_status=status_name, retry_after=_seconds(retry_after)
        )
    cls = _BY_GRPC.get(status_name, ServerError)
    code = code or status_name.lower()
    return cls(message or status_name, code=code, grpc_status=status_name)


__all__ = [
    "ShellPGAError",
    "InvalidInput",
    "Unauthorized",
    "Forbidden",
    "NotFound",
    "Conflict",
    "TooLarge",
    "NotAcceptable",
    "ServerError",
    "Unavailable",
    "Overloaded",
    "JobFailed",
    "Timeout",
    "error_class",
    "from_problem",
    "from_frame_error",
    "from_grpc",
]
