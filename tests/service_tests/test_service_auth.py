"""API keys and scopes on a real server, and the refusal to serve other machines without keys."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import pytest

from .helpers import REPO, assert_problem, free_port, server_env, tube_files

READ, FIT, ADMIN = "reader-key-0001", "fitter-key-0001", "admin-key-00001"
HASHED_ADMIN = "the-hashed-admin-key"


@pytest.fixture(scope="module")
def secured(make_server):
    hashed = "sha256:" + hashlib.sha256(HASHED_ADMIN.encode()).hexdigest()
    keys = f"{READ}:read,{FIT}:fit,{ADMIN}:admin,{hashed}:admin"
    return make_server("secured", SHELLPGA_API_KEYS=keys)


def auth(key):
    return {"Authorization": f"Bearer {key}"}


def test_probes_stay_open(secured):
    c = secured.client
    assert c.get("/healthz").status_code == 200
    r = c.get("/readyz")
    assert r.status_code == 200 and r.json()["auth"] is True
    assert c.get("/metrics").status_code == 200


def test_missing_and_wrong_keys_are_401(secured):
    c = secured.client
    for path in ("/v1/models", "/v1/datasets", "/v1/jobs", f"/v1/jobs/{'0' * 32}/events"):
        r = c.get(path)
        body = assert_problem(r, 401, "missing API key", code="unauthorized")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(c.get(path, headers=auth("not-a-key-at-all")), 401, "invalid API key")
        assert_problem(c.get(path, headers={"Authorization": f"Basic {READ}"}), 401, "missing")
        assert READ not in body["detail"]
    r = c.post("/v1/datasets", files=tube_files()[:2])
    assert_problem(r, 401, "missing API key")


def test_scopes(secured):
    c = secured.client
    for key in (READ, FIT, ADMIN, HASHED_ADMIN):
        assert c.get("/v1/models", headers=auth(key)).status_code == 200
        assert c.get("/v1/jobs", headers=auth(key)).status_code == 200
    for key in (READ, FIT):
        r = c.post("/v1/datasets", files=tube_files()[:2], headers=auth(key))
        body = assert_problem(r, 403, "lacks the 'admin' scope", code="forbidden")
        assert key not in body["detail"]
        assert_problem(c.delete(f"/v1/models/{'f' * 64}", headers=auth(key)), 403, "admin")
        assert_problem(c.delete(f"/v1/jobs/{'0' * 32}", headers=auth(key)), 403, "admin")
        r = c.post("/v1/models", json={"dataset_id": "0" * 32}, headers=auth(key))
        assert_problem(r, 403, "admin")
    # admin passes the check and reaches validation (422 / 404, not 401 / 403)
    r = c.post("/v1/datasets", files=tube_files()[:2], headers=auth(ADMIN))
    assert r.status_code == 201, r.text
    ds = r.json()["id"]
    r = c.post("/v1/models", json={"dataset_id": ds, "K": 0}, headers=auth(HASHED_ADMIN))
    assert_problem(r, 422, "body.K")
    assert c.get(f"/v1/datasets/{ds}", headers=auth(READ)).status_code == 200
    assert c.delete(f"/v1/datasets/{ds}", headers=auth(HASHED_ADMIN)).status_code == 204
    assert_problem(c.get(f"/v1/models/{'f' * 64}", headers=auth(READ)), 404, "no model")


def _refused(argv, tmp_path, **env):
    e = server_env(tmp_path / "data", {k: str(v) for k, v in env.items()})
    return subprocess.run(
        [sys.executable, *argv], env=e, cwd=REPO, capture_output=True, text=True, timeout=120
    )


def test_non_loopback_without_keys_refuses_to_start(tmp_path):
    port = str(free_port())
    r = _refused(
        ["-m", "shellpga.cli.main", "serve", "--host", "0.0.0.0", "--port", port], tmp_path
    )
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "refusing to serve on 0.0.0.0" in r.stderr and "API keys" in r.stderr
    # the environment, through the uvicorn factory, is refused the same way
    r = _refused(
        ["-m", "uvicorn", "--factory", "shellpga.service.app:create_app", "--port", port],
        tmp_path,
        SHELLPGA_HOST="::",
    )
    assert r.returncode != 0 and "refusing to serve on ::" in r.stderr + r.stdout
    # bad settings are named
    r = _refused(
        ["-m", "shellpga.cli.main", "serve", "--port", port], tmp_path, SHELLPGA_API_KEYS="x"
    )
    assert r.returncode == 2 and "api_keys" in r.stderr
