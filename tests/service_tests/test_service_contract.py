"""The OpenAPI document against what the server does (issue 27, item 2): 405 carries a complete
`Allow`, path ids declare the patterns the server checks, undecodable bodies get the documented
422, and the statuses every body or id can cause are documented."""

from __future__ import annotations

import re

import pytest

from .helpers import assert_problem

#: Concrete values of the path parameters that match their documented patterns.
VALID = {
    "model_id": "no-such-model",
    "dataset_id": "0" * 32,
    "job_id": "0" * 32,
    "session_id": "0" * 32,
    "j": "1",
    "index": "0",
    "k": "0",
}
ID_PATTERN = "^(?:[0-9a-f]{32})$"
MODEL_PATTERN = "^(?:[0-9a-f]{64}|[A-Za-z0-9][A-Za-z0-9._-]{0,63})$"
DATASET_PATTERN = "^(?:[0-9a-f]{32}|[A-Za-z0-9][A-Za-z0-9._-]{0,63})$"  # an id or a name
PATTERNS = {
    "dataset_id": DATASET_PATTERN,
    "job_id": ID_PATTERN,
    "session_id": ID_PATTERN,
    "model_id": MODEL_PATTERN,
}
#: Values outside the patterns (each must be refused with the documented 422).
INVALID = {
    "dataset_id": ["a" * 65, "-leading-dash", "has space", "%2e%2e"],
    "job_id": ["abc", "0" * 31 + "G", "%2e%2e"],
    "session_id": ["0" * 32 + "0", "x" * 32],
    "model_id": ["a" * 65, "-leading-dash", "has space", "%2e%2e"],
}


@pytest.fixture(scope="module")
def openapi(client) -> dict:
    r = client.get("/openapi.json")
    assert r.status_code == 200
    return r.json()


def _concrete(template: str) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: VALID[m.group(1)], template)


def _regex(template: str) -> re.Pattern:
    return re.compile(re.sub(r"\\\{\w+\\\}", "[^/]+", re.escape(template)) + "$")


def test_405_carries_every_allowed_method(client, openapi):
    """For every documented path, OPTIONS and an undocumented method get 405 with `Allow` naming
    exactly the methods documented for that URL: those of the most specific templates that
    match it (fewest parameters, as the router dispatches: /v1/models/upload is not read as
    /v1/models/{model_id})."""
    paths = openapi["paths"]
    checked = 0
    for template in paths:
        url = _concrete(template)
        matching = [t for t in paths if _regex(t).match(url)]
        fewest = min(t.count("{") for t in matching)
        expected = {m.upper() for t in matching if t.count("{") == fewest for m in paths[t]}
        for method in ("OPTIONS", "PATCH", "PUT"):
            if method in expected:
                continue
            r = client.request(method, url)
            assert r.status_code == 405, (method, url, r.status_code, r.text)
            allow = {m.strip() for m in r.headers.get("allow", "").split(",") if m.strip()}
            assert allow == expected, (method, url, allow, expected)
            body = assert_problem(r, 405, method, code="method_not_allowed")
            assert all(m in body["detail"] for m in expected)
            checked += 1
    assert checked > 20
    r = client.options("/v1/models")
    assert r.headers["allow"] == "GET, POST"
    assert client.options("/v1/models/upload").headers["allow"] == "POST"
    for method in ("GET", "DELETE"):  # not a model named "upload"
        r = client.request(method, "/v1/models/upload")
        assert r.status_code == 405 and r.headers["allow"] == "POST", (method, r.text)


def test_path_ids_declare_the_server_patterns(openapi):
    seen = set()
    for template, ops in openapi["paths"].items():
        for method, op in ops.items():
            for p in op.get("parameters", []):
                if p["in"] == "path" and p["name"] in PATTERNS:
                    assert p["schema"].get("pattern") == PATTERNS[p["name"]], (method, template)
                    assert p["schema"]["type"] == "string"
                    seen.add(p["name"])
                    assert {"404", "422"} <= set(op["responses"]), (method, template)
    assert seen == set(PATTERNS)
    # the query filter of the fit sessions takes a model reference too
    query = openapi["paths"]["/v1/fits"]["get"]["parameters"]
    assert next(p for p in query if p["name"] == "model_id")["schema"]["pattern"] == MODEL_PATTERN


def test_ids_outside_the_pattern_are_the_documented_422(client, openapi):
    """Every GET or DELETE route with an id: a value the documented pattern refuses is a 422 naming
    the id, a value it accepts that names nothing a 404 (the statuses both documented)."""
    checked = 0
    for template, ops in openapi["paths"].items():
        names = re.findall(r"\{(\w+)\}", template)
        for method in ("get", "delete"):
            if method not in ops:
                continue
            for name in (n for n in names if n in PATTERNS):
                for bad in INVALID[name]:
                    assert not re.search(PATTERNS[name], bad)
                    url = _concrete(template).replace(VALID[name], bad, 1)
                    r = client.request(method.upper(), url)
                    assert r.status_code == 422, (method, url, r.status_code, r.text)
                    assert "422" in ops[method]["responses"]
                    assert r.json()["code"] in ("invalid_id", "validation_error")
                    checked += 1
                assert re.search(PATTERNS[name], VALID[name])
                r = client.request(method.upper(), _concrete(template))
                assert r.status_code == 404, (method, template, r.status_code, r.text)
    assert checked > 40


def test_unparseable_json_body_is_the_documented_422(client, openapi):
    assert "422" in openapi["paths"]["/v1/models"]["post"]["responses"]
    bodies = [
        b'{"dataset_id": ',  # truncated JSON
        b"not json at all",
        b'{"dataset_id": "\xff\xfe"}',  # not UTF-8 (FastAPI's own answer was a 400)
        b"\xff" * 10,
    ]
    for body in bodies:
        r = client.post("/v1/models", content=body, headers={"Content-Type": "application/json"})
        assert_problem(r, 422, code="validation_error")
        assert r.json()["errors"][0]["loc"].startswith("body")
    # the same for the other JSON routes
    for url in ("/v1/fits", f"/v1/models/{VALID['model_id']}/reconstruct"):
        r = client.post(url, content=b"\xff\xfe", headers={"Content-Type": "application/json"})
        assert r.status_code == 422, (url, r.text)
    assert client.get("/healthz").status_code == 200


def test_every_body_and_id_status_is_documented(openapi):
    """What any request body can cause (413 over the limit, 422 invalid) and any path or query
    parameter (422; 404 for ids) is in the operation's responses."""
    for template, ops in openapi["paths"].items():
        for method, op in ops.items():
            need = set()
            if "requestBody" in op:
                need |= {"413", "422"}
            params = op.get("parameters", [])
            if any(p["in"] == "path" for p in params):
                need |= {"404", "422"}
            if any(p["in"] == "query" for p in params):
                need |= {"422"}
            missing = need - set(op["responses"])
            assert not missing, (method, template, missing)
