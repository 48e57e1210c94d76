"""The viewer's static route without a browser: the built page with its security headers, only
plain file names of its folder, and without a build (npm missing) a 503 page saying how to
build it while the rest of the server runs."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from shellpga.service.routers import viewer


@pytest.fixture
def client(tmp_path, monkeypatch):
    monkeypatch.setattr(viewer, "STATIC_DIR", tmp_path)
    app = FastAPI()
    app.include_router(viewer.router)
    return TestClient(app), tmp_path


def test_without_a_build_the_page_says_how_to_build_it(client):
    c, _ = client
    r = c.get("/viewer/")
    assert r.status_code == 503
    assert "The viewer was not built" in r.text and "scripts/bootstrap.sh" in r.text


def test_the_built_page_its_assets_and_nothing_else(client):
    c, folder = client
    (folder / "index.html").write_text("<!doctype html><title>v</title>")
    (folder / "viewer.js").write_text("console.log(1)")
    (folder / "__init__.py").write_text("")
    assert c.get("/", follow_redirects=False).headers["location"] == "/viewer/"
    assert c.get("/viewer", follow_redirects=False).headers["location"] == "/viewer/"
    r = c.get("/viewer/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert c.get("/viewer/viewer.js").headers["content-type"].startswith("text/javascript")
    for name in ("__init__.py", "missing.js", "..%2F__init__.py", "..%2F..%2Fpyproject.toml"):
        assert c.get(f"/viewer/{name}").status_code == 404, name
