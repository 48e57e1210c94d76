"""Health, readiness, metrics and the OpenAPI document of a real server."""

from __future__ import annotations

import re

CONTRACT = {
    "/healthz": {"get"},
    "/readyz": {"get"},
    "/metrics": {"get"},
    "/v1/datasets": {"get", "post"},
    "/v1/datasets/{dataset_id}": {"get", "delete"},
    "/v1/jobs": {"get"},
    "/v1/jobs/{job_id}": {"get", "delete"},
    "/v1/jobs/{job_id}/events": {"get"},
    "/v1/models": {"get", "post"},
    "/v1/models/upload": {"post"},
    "/v1/models/{model_id}": {"get", "delete"},
    "/v1/models/{model_id}/mean": {"get"},
    "/v1/models/{model_id}/variations/{j}": {"get"},
    "/v1/models/{model_id}/file": {"get"},
}


def test_health_and_readiness(client):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ready" and body["degraded"] == []
    assert body["demo"]["state"] == "off"  # SHELLPGA_DEMO=0 in the tests
    assert body["auth"] is False
    assert isinstance(body["models"], int) and isinstance(body["jobs"], dict)


def test_metrics_exposition(client, built):
    client.get(f"/v1/models/{built['model_id']}/mean")
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in (
        "shellpga_http_request_duration_seconds",
        "shellpga_jobs",
        "shellpga_jobs_finished_total",
        "shellpga_build_duration_seconds",
        "shellpga_models_loaded",
        "shellpga_frames_fitted_total",
        "shellpga_fit_frame_seconds",
    ):
        assert name in text, name
    assert 'shellpga_jobs{kind="build",state="succeeded"}' in text
    # the server built a model: its element kernels hold executables, a handful whatever the mesh
    (compiled,) = re.findall(r"^shellpga_compiled_kernels (\S+)$", text, re.M)
    assert 0 < float(compiled) <= 64
    # latency by route template, not by raw path (no id explosion)
    assert 'route="/v1/models/{model_id}/mean"' in text
    assert built["model_id"] not in text


def test_openapi_is_complete(client):
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for path, methods in CONTRACT.items():
        assert path in paths, path
        assert methods <= set(paths[path]), (path, set(paths[path]))
    schemas = doc["components"]["schemas"]
    for name in (
        "BuildRequest",
        "DatasetInfo",
        "JobAccepted",
        "JobInfo",
        "ModelInfo",
        "ModelSummary",
        "MeshJSON",
        "Problem",
        "Readiness",
    ):
        assert name in schemas, name
    for path, ops in paths.items():
        for method, op in ops.items():
            codes = set(op["responses"])
            ok = {c for c in codes if c.startswith("2")}
            assert ok, (method, path)
            if path.startswith("/v1/"):
                assert "422" in codes or method == "get" and path in ("/v1/datasets", "/v1/models")
    # the session's server has no API keys: loopback clients need none, and the document says so
    # (a server with keys declares HTTPBearer: test_service_schemathesis.py)
    assert "securitySchemes" not in doc["components"]
    assert not any("security" in op for ops in paths.values() for op in ops.values())
    assert "no API keys" in doc["info"]["description"]


def test_unknown_route_is_a_json_404(client):
    r = client.get("/v1/nothing-here")
    assert r.status_code == 404
    assert r.json()["code"] == "not_found"
