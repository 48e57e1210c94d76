"""API keys: bearer tokens with scopes (read, fit, admin), and the bind-address rule.

- With keys configured (`Settings.api_keys`), every /v1 route requires `Authorization: Bearer
  <key>`: missing or unknown key -> 401, a key without the route's scope -> 403. admin includes
  fit, fit includes read. /healthz, /readyz and /metrics stay open (probes and scrapers).
- Without keys the server is for its own machine: it refuses to start on a non-loopback address
  (`check_bind`), and, should it be bound to one anyway (uvicorn flags bypassing the settings),
  answers 403 to every client that is not on loopback.

Keys are kept as SHA-256 digests in memory and compared in constant time. Routers declare access
with `Depends(require(Scope.read))` etc.; WebSocket routes with
`Depends(require_websocket(Scope.fit))` (token from the Authorization header or `?token=`).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

from fastapi import Depends, Request, WebSocket, WebSocketException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from shellpga.api.schemas import Scope

from .errors import Forbidden, InsecureConfiguration, Unauthorized
from .settings import Settings, is_loopback

IMPLIED: dict[Scope, frozenset[Scope]] = {
    Scope.admin: frozenset({Scope.admin, Scope.fit, Scope.read}),
    Scope.fit: frozenset({Scope.fit, Scope.read}),
    Scope.read: frozenset({Scope.read}),
}


@dataclass(frozen=True)
class Principal:
    """Who is calling: `key` is a short fingerprint of the key (never the key), or 'local'."""

    key: str
    scopes: frozenset[Scope]


LOCAL = Principal("local", IMPLIED[Scope.admin])


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


class KeyRing:
    def __init__(self, api_keys: dict[str, list[Scope]]):
        self._keys: list[tuple[bytes, frozenset[Scope]]] = []
        for key, scopes in api_keys.items():
            if key.startswith("sha256:") and len(key) == 71:
                digest = bytes.fromhex(key[7:])
            else:
                digest = _digest(key)
            granted = frozenset().union(*(IMPLIED[Scope(s)] for s in scopes))
            self._keys.append((digest, granted))

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def authenticate(self, token: str) -> Principal | None:
        presented = _digest(token)
        found = None
        for digest, scopes in self._keys:  # no early exit: constant time in the key count
            if hmac.compare_digest(presented, digest):
                found = Principal(presented.hex()[:12], scopes)
        return found


def check_bind(settings: Settings) -> None:
    """Refuse a configuration that would expose the server without API keys."""
    if not settings.loopback_only and not settings.auth_enabled:
        raise InsecureConfiguration(
            f"refusing to serve on {settings.host}: a non-loopback address needs API keys "
            "(set SHELLPGA_API_KEYS, e.g. '<key>:admin'), or bind 127.0.0.1"
        )


def authorize(services, token: str | None, client_host: str | None, scope: Scope) -> Principal:
    """The caller's principal for `scope`, or Unauthorized / Forbidden (see the module doc)."""
    keys: KeyRing = services.keys
    if not keys.enabled:
        if client_host is None or not is_loopback(client_host):
            raise Forbidden(
                "this server has no API keys configured and serves clients on its own machine only"
            )
        return LOCAL
    if not token:
        raise Unauthorized("missing API key: send the header 'Authorization: Bearer <key>'")
    principal = keys.authenticate(token)
    if principal is None:
        raise Unauthorized("invalid API key")
    if scope not in principal.scopes:
        have = ", ".join(sorted(s.value for s in principal.scopes))
        raise Forbidden(f"this API key lacks the '{scope.value}' scope (it has: {have})")
    return principal


bearer = HTTPBearer(
    auto_error=False,
    description="An API key (required when the server has keys configured).",
)


def drop_security_requirements(document: dict) -> dict:
    """The OpenAPI `document` of a server without API keys: no route asks for a bearer key
    (loopback clients are served without one), and the scheme is gone."""
    for operations in document.get("paths", {}).values():
        for operation in operations.values():
            operation.pop("security", None)
    schemes = document.get("components", {}).get("securitySchemes", {})
    schemes.pop("HTTPBearer", None)
    if not schemes:
        document.get("components", {}).pop("securitySchemes", None)
    info = document.setdefault("info", {})
    info["description"] = (
        info.get("description", "") + "\n\nThis server has no API keys configured: it serves "
        "loopback clients only, and no request needs an Authorization header."
    )
    return document


def require(scope: Scope):
    """A dependency granting access to callers with `scope`; returns their `Principal`."""

    def dependency(
        request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)
    ) -> Principal:
        token = credentials.credentials if credentials is not None else None
        client = request.client.host if request.client else None
        return authorize(request.app.state.services, token, client, scope)

    dependency.__name__ = f"require_{scope.value}"
    dependency.scope = scope  # read back from the route table by the tests
    return dependency


def require_websocket(scope: Scope):
    """`require` for WebSocket routes: the key from the Authorization header or `?token=`
    (browsers cannot set headers on a WebSocket); refusals close the handshake with 1008 and
    the reason."""

    def dependency(websocket: WebSocket) -> Principal:
        token = websocket_token(websocket.headers, websocket.query_params)
        client = websocket.client.host if websocket.client else None
        try:
            return authorize(websocket.app.state.services, token, client, scope)
        except (Unauthorized, Forbidden) as exc:
            raise WebSocketException(
                code=status.WS_1008_POLICY_VIOLATION, reason=exc.detail
            ) from None

    dependency.__name__ = f"require_websocket_{scope.value}"
    dependency.scope = scope
    return dependency


def websocket_token(headers, query_params) -> str | None:
    """The bearer token of a WebSocket handshake: the Authorization header, else ?token=."""
    auth = headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    if scheme.lower() == "bearer" and token:
        return token.strip()
    return query_params.get("token") or None


__all__ = [
    "KeyRing",
    "LOCAL",
    "Principal",
    "authorize",
    "check_bind",
    "require",
    "require_websocket",
    "websocket_token",
    "InsecureConfiguration",
]
