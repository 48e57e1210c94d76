"""Every route's scope, read from the route tables of REST, WebSocket and gRPC: a new route or
RPC without a scope, or with another scope than this table says, fails here."""

from __future__ import annotations

import pytest
from shellpga.api.schemas import Scope

READ, FIT, ADMIN = Scope.read, Scope.fit, Scope.admin

#: (methods, path) -> the scope the route requires; None: open (probes and scrapers).
REST_SCOPES = {
    ("POST", "/v1/datasets"): ADMIN,
    ("GET", "/v1/datasets"): READ,
    ("GET", "/v1/datasets/{dataset_id}"): READ,
    ("GET", "/v1/datasets/{dataset_id}/meshes/{index}"): READ,
    ("DELETE", "/v1/datasets/{dataset_id}"): ADMIN,
    ("POST", "/v1/fits"): FIT,
    ("GET", "/v1/fits"): READ,
    ("GET", "/v1/fits/{session_id}"): READ,
    ("DELETE", "/v1/fits/{session_id}"): FIT,
    ("POST", "/v1/fits/{session_id}/frames"): FIT,
    ("WS", "/v1/fits/{session_id}/stream"): FIT,
    ("POST", "/v1/fits/{session_id}/recording"): FIT,
    ("GET", "/v1/fits/{session_id}/sequence"): READ,
    ("GET", "/v1/fits/{session_id}/markers"): READ,
    ("GET", "/v1/fits/{session_id}/frames/{k}/mesh"): READ,
    ("GET", "/v1/fits/{session_id}/frames"): READ,
    ("GET", "/healthz"): None,
    ("GET", "/readyz"): None,
    ("GET", "/metrics"): None,
    # the web viewer's static page (its API calls send the user's key)
    ("GET", "/"): None,
    ("GET", "/viewer"): None,
    ("GET", "/viewer/"): None,
    ("GET", "/viewer/{name}"): None,
    ("GET", "/v1/jobs"): READ,
    ("GET", "/v1/jobs/{job_id}"): READ,
    ("DELETE", "/v1/jobs/{job_id}"): ADMIN,
    ("GET", "/v1/jobs/{job_id}/events"): READ,
    ("POST", "/v1/models"): ADMIN,
    ("GET", "/v1/models"): READ,
    ("POST", "/v1/models/upload"): ADMIN,
    ("DELETE/GET", "/v1/models/upload"): READ,  # 405: the path takes POST only
    ("GET", "/v1/models/{model_id}"): READ,
    ("DELETE", "/v1/models/{model_id}"): ADMIN,
    ("GET", "/v1/models/{model_id}/mean"): READ,
    ("GET", "/v1/models/{model_id}/variations/{j}"): READ,
    ("GET", "/v1/models/{model_id}/file"): READ,
    ("POST", "/v1/models/{model_id}/project"): FIT,
    ("POST", "/v1/models/{model_id}/reconstruct"): FIT,
    ("POST", "/v1/models/{model_id}/edit"): FIT,
}

#: RPC name -> scope.
GRPC_SCOPES = {
    "GetModel": READ,
    "ListModels": READ,
    "GetFitSession": READ,
    "PlayFrames": READ,
    "Project": FIT,
    "Reconstruct": FIT,
    "FitStream": FIT,
}


def _scopes(dependant) -> list[Scope]:
    """The scopes of `security.require` dependencies anywhere in a route's dependency tree."""
    found = []
    for d in dependant.dependencies:
        scope = getattr(d.call, "scope", None)
        if scope is not None:
            found.append(scope)
        found += _scopes(d)
    return found


def test_every_rest_and_websocket_route_has_its_scope():
    from shellpga.service.app import _router_modules

    seen = {}
    for module in _router_modules():
        for route in module.router.routes:
            methods = "/".join(sorted(getattr(route, "methods", None) or ["WS"]))
            scopes = _scopes(route.dependant)
            assert len(scopes) <= 1, f"{methods} {route.path}: several scopes {scopes}"
            seen[(methods, route.path)] = scopes[0] if scopes else None
    missing = set(REST_SCOPES) - set(seen)
    assert not missing, f"routes in the table but not served: {sorted(missing)}"
    for key, scope in seen.items():
        assert key in REST_SCOPES, f"a new route {key} (scope {scope}): add it to REST_SCOPES"
        assert scope == REST_SCOPES[key], f"{key}: scope {scope}, the table says {REST_SCOPES[key]}"
    for (methods, path), scope in seen.items():
        if path.startswith("/v1"):
            assert scope is not None, f"{methods} {path} is open"


def test_every_rpc_has_its_scope():
    pytest.importorskip("grpc")
    from shellpga.api.grpc_stubs import shellpga_pb2 as pb
    from shellpga.service.grpc_api.servicer import ShellPGAServicer

    [service] = pb.DESCRIPTOR.services_by_name.values()
    names = {m.name for m in service.methods}
    assert names == set(GRPC_SCOPES), f"RPCs {sorted(names ^ set(GRPC_SCOPES))}: update the table"
    for name in names:
        method = getattr(ShellPGAServicer, name)
        assert getattr(method, "scope", None) == GRPC_SCOPES[name], name
