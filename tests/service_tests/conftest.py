"""Fixtures of the service tests: real servers (see `helpers.Server`), the session's dataset and
its model built as a job while its progress is watched by polling and by Server-Sent Events."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import httpx
import pytest

from .helpers import BUILD, UPLOAD_LIMIT, Server, read_events, tube_files


@contextlib.contextmanager
def server_factory(tmp_path_factory):
    """A factory make(name, data_dir=None, args=(), cli=False, **env) -> a started Server on a
    fresh data directory (`args`: more uvicorn options; `cli`: run `shellpga serve`); every
    server it made is stopped on exit."""
    servers: list[Server] = []

    def make(
        name: str = "server",
        data_dir: Path | None = None,
        args: tuple = (),
        cli: bool = False,
        **env,
    ) -> Server:
        base = tmp_path_factory.mktemp(name)
        env = {k: str(v) for k, v in env.items()}
        server = Server(data_dir or base / "data", env, name, args, cli)
        servers.append(server)
        return server.start()

    try:
        yield make
    finally:
        for s in servers:
            s.stop()


@pytest.fixture(scope="module")
def make_server(tmp_path_factory):
    """make_server(name, **env) -> a started Server (see `server_factory`), stopped at the end of
    the test module: a server holds a gigabyte or two of compiled kernels, and a two-worker run
    on a 24 GB machine must not keep one per module to the end of the session."""
    with server_factory(tmp_path_factory) as make:
        yield make


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Server:
    """The session's server: the dataset, its model and most service tests share it."""
    with server_factory(tmp_path_factory) as make:
        yield make("main", SHELLPGA_MAX_UPLOAD_BYTES=UPLOAD_LIMIT)


@pytest.fixture(scope="session")
def client(server) -> httpx.Client:
    return server.client


@pytest.fixture(scope="session")
def dataset(client) -> dict:
    r = client.post("/v1/datasets", files=tube_files(), data={"name": "tubes"})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="session")
def built(client, dataset) -> dict:
    """The session model, built as a job: {"job", "accepted", "polls", "events", "model_id"}."""
    r = client.post("/v1/models", json={"dataset_id": dataset["id"], **BUILD, "name": "tubes"})
    assert r.status_code == 202, r.text
    accepted = r.json()
    job_id = accepted["job_id"]
    events: list = []
    errors: list = []

    def watch():
        try:
            with httpx.Client(base_url=str(client.base_url), timeout=180.0) as c:
                events.extend(read_events(c, accepted["events"], timeout=180.0))
        except Exception as exc:  # reported by the test
            errors.append(exc)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    polls = []
    deadline = time.monotonic() + 180.0
    while time.monotonic() < deadline:
        info = client.get(f"/v1/jobs/{job_id}").json()
        polls.append(info)
        if info["state"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.2)
    watcher.join(30.0)
    assert not errors, errors
    job = polls[-1]
    assert job["state"] == "succeeded", job
    return {
        "job": job,
        "accepted": accepted,
        "location": r.headers.get("location"),
        "polls": polls,
        "events": events,
        "model_id": job["model_id"],
    }


@pytest.fixture(scope="session")
def model_file(client, built) -> bytes:
    r = client.get(f"/v1/models/{built['model_id']}/file")
    assert r.status_code == 200, r.text
    return r.content


@pytest.fixture(scope="session")
def model(model_file, tmp_path_factory):
    """The session model as loaded by core from the downloaded file."""
    from shellpga.core import load_model

    path = tmp_path_factory.mktemp("model") / "tubes.spga"
    path.write_bytes(model_file)
    return load_model(path)
