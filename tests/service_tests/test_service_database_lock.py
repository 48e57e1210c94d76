"""The database locked by another writer: a write waits (SQLite's busy timeout), then gets 503
database_busy with Retry-After; nothing is half stored, reads go on, and the write succeeds once
the lock is gone."""

from __future__ import annotations

import sqlite3

import pytest

from .helpers import assert_problem, tube_files

BUSY_SECONDS = 0.5


@pytest.fixture(scope="module")
def locked_server(make_server):
    return make_server("dblock", SHELLPGA_DB_BUSY_SECONDS=BUSY_SECONDS)


def test_a_write_while_another_writer_holds_the_lock(locked_server):
    c = locked_server.client
    datasets_dir = locked_server.data_dir / "datasets"
    before = c.get("/v1/datasets").json()
    files_before = sorted(datasets_dir.iterdir()) if datasets_dir.exists() else []
    other = sqlite3.connect(locked_server.data_dir / "shellpga.db", timeout=0.1)
    try:
        other.execute("BEGIN EXCLUSIVE")  # another process's writer, holding the lock
        r = c.post("/v1/datasets", files=tube_files()[:2], data={"name": "blocked"})
        body = assert_problem(r, 503, "locked by another writer", "retry", code="database_busy")
        assert r.headers["Retry-After"] == "1", body
        # readers are not blocked (WAL), and nothing of the refused upload was kept
        assert c.get("/v1/datasets").json() == before
        assert c.get("/readyz").status_code == 200
    finally:
        other.rollback()
        other.close()
    files_after = sorted(datasets_dir.iterdir()) if datasets_dir.exists() else []
    assert files_after == files_before
    r = c.post("/v1/datasets", files=tube_files()[:2], data={"name": "after"})
    assert r.status_code == 201, r.text
    names = [d["name"] for d in c.get("/v1/datasets").json()["datasets"]]
    assert "after" in names and "blocked" not in names


def test_grpc_answers_a_locked_database_unavailable():
    import grpc
    from shellpga.service.db import is_database_busy
    from shellpga.service.grpc_api.status import status_of
    from sqlalchemy.exc import OperationalError

    locked = OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked"))
    other = OperationalError("SELECT", {}, sqlite3.OperationalError("no such table: x"))
    assert is_database_busy(locked) and not is_database_busy(other)
    assert not is_database_busy(RuntimeError("database is locked"))
    code, message, rest_code = status_of(locked)
    assert code == grpc.StatusCode.UNAVAILABLE and rest_code == "database_busy"
    assert "locked by another writer" in message
    assert status_of(other)[0] == grpc.StatusCode.INTERNAL
