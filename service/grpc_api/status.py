"""API keys and errors of the gRPC service, the same as REST's (service/security.py, errors.py).

Every RPC method is wrapped by `rpc(scope)`: it refuses calls before start-up is done
(UNAVAILABLE), authorizes the caller (`authorization: Bearer <key>` metadata; without keys, only
loopback peers) and turns what the method raises into a status with a message:

    ServiceError -> by its HTTP status (401 UNAUTHENTICATED, 403 PERMISSION_DENIED, 404 NOT_FOUND,
                    400/406/422 INVALID_ARGUMENT, 409 FAILED_PRECONDITION, 413
                    RESOURCE_EXHAUSTED, 503 UNAVAILABLE);
    a full disk  -> RESOURCE_EXHAUSTED (REST's 507; core's StorageFullError or an OSError of
                    ENOSPC/EDQUOT);
    core errors  -> by the HTTP status REST gives them (`errors.core_error_status`): the input's
                    problems and failed solves (REST's 422 "solver error: ...") INVALID_ARGUMENT;
    pydantic ValidationError -> INVALID_ARGUMENT naming the fields;
    the database locked by another writer past its busy timeout -> UNAVAILABLE (database_busy);
    every solve slot taken (`admission.py`) -> UNAVAILABLE (overloaded, with the trailing
                    metadata `retry-after`, REST's header);
    anything else -> INTERNAL with a fixed message (the traceback goes to the server log).

The REST error code (`marker_error`, `not_found`, ...) travels as the trailing metadata
`shellpga-code`, so clients can raise the same typed exceptions for both transports.
"""

from __future__ import annotations

import functools
import inspect
import logging
from collections.abc import Callable
from urllib.parse import unquote

import grpc
from pydantic import ValidationError
from shellpga.api.schemas import Scope
from shellpga.core import is_storage_full
from shellpga.core.errors import ShellPGAError

from ..db import is_database_busy
from ..errors import (
    DATABASE_BUSY,
    NotReady,
    ServiceError,
    core_error_status,
    storage_full_detail,
)
from ..security import Principal, authorize, websocket_token

log = logging.getLogger("shellpga.service.grpc")

#: Trailing metadata key carrying the REST error code.
CODE_KEY = "shellpga-code"
#: Trailing metadata key carrying REST's Retry-After (seconds) where the call may be retried.
RETRY_AFTER_KEY = "retry-after"
INTERNAL_MESSAGE = "internal server error (the server log has the details)"

_BY_HTTP: dict[int, grpc.StatusCode] = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,
    404: grpc.StatusCode.NOT_FOUND,
    406: grpc.StatusCode.INVALID_ARGUMENT,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    503: grpc.StatusCode.UNAVAILABLE,
    507: grpc.StatusCode.RESOURCE_EXHAUSTED,
}


def validation_detail(exc: ValidationError) -> str:
    """'field.path: message; ...' of a pydantic error (as REST's 422 detail)."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()))
        message = "unknown field" if e.get("type") == "extra_forbidden" else e.get("msg", "")
        parts.append(f"{loc}: {message}" if loc else str(message))
    return "; ".join(parts) or "invalid request"


def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str, str]:
    """(status code, message, REST error code) of an exception raised by an RPC."""
    if isinstance(exc, ShellPGAError):
        # as REST answers it (a solve that fails on this input is a 422 there, not a 500)
        status, code, detail = core_error_status(exc)
        return _BY_HTTP.get(status, grpc.StatusCode.INVALID_ARGUMENT), detail, code
    if isinstance(exc, ServiceError):
        return _BY_HTTP.get(exc.status, grpc.StatusCode.INTERNAL), exc.detail, exc.code
    if isinstance(exc, ValidationError):
        return grpc.StatusCode.INVALID_ARGUMENT, validation_detail(exc), "validation_error"
    if is_storage_full(exc):
        return grpc.StatusCode.RESOURCE_EXHAUSTED, storage_full_detail(exc), "insufficient_storage"
    if is_database_busy(exc):
        return grpc.StatusCode.UNAVAILABLE, DATABASE_BUSY, "database_busy"
    return grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE, "internal_error"


def peer_host(peer: str) -> str | None:
    """The address of a gRPC peer string ('ipv4:127.0.0.1:5000', 'ipv6:%5B::1%5D:5000'), or None
    for other transports."""
    kind, _, rest = peer.partition(":")
    if kind not in ("ipv4", "ipv6"):
        return None
    host = unquote(rest).rpartition(":")[0]
    return host.strip("[]") or None


def admit(services, context: grpc.ServicerContext, scope: Scope) -> Principal:
    """The caller's principal for `scope` (NotReady, Unauthorized or Forbidden otherwise)."""
    if not services.ready:
        raise NotReady("starting: loading models and recovering jobs")
    metadata = {k.lower(): v for k, v in context.invocation_metadata() if isinstance(v, str)}
    token = websocket_token(metadata, {})
    return authorize(services, token, peer_host(context.peer()), scope)


def _abort(context: grpc.ServicerContext, exc: BaseException) -> None:
    code, message, rest_code = status_of(exc)
    if code is grpc.StatusCode.INTERNAL and not isinstance(exc, ShellPGAError):
        log.error("gRPC call failed unexpectedly", exc_info=exc)
    metadata = [(CODE_KEY, rest_code)]
    if isinstance(exc, ServiceError) and exc.headers and "Retry-After" in exc.headers:
        metadata.append((RETRY_AFTER_KEY, exc.headers["Retry-After"]))  # REST's header
    context.set_trailing_metadata(tuple(metadata))
    context.abort(code, message)


def _gone(exc: BaseException, context: grpc.ServicerContext) -> bool:
    """Whether the call ended on the client's side (cancelled, disconnected, deadline)."""
    return isinstance(exc, grpc.RpcError) or not context.is_active()


def rpc(scope: Scope) -> Callable:
    """Decorates a servicer method (unary, or a generator for streaming replies); the servicer
    has `services` (see the module docstring)."""

    def wrap(method: Callable) -> Callable:
        if inspect.isgeneratorfunction(method):

            @functools.wraps(method)
            def streaming(self, request, context):
                try:
                    admit(self.services, context, scope)
                    yield from method(self, request, context)
                except Exception as exc:
                    if _gone(exc, context):
                        log.info("gRPC %s: the client went away", method.__name__)
                        return
                    _abort(context, exc)

            streaming.scope = scope  # read back by the tests, per RPC
            return streaming

        @functools.wraps(method)
        def unary(self, request, context):
            try:
                admit(self.services, context, scope)
                return method(self, request, context)
            except Exception as exc:
                if _gone(exc, context):
                    return None
                _abort(context, exc)

        unary.scope = scope
        return unary

    return wrap
