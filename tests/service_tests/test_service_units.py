"""In-process checks of service parts a real server cannot easily be made to show: the job
recovery policy in every case, settings parsing, key checks for remote clients, content
negotiation, ambiguous model names."""

from __future__ import annotations

import hashlib

import pytest
from fastapi import WebSocket  # module level: the route's annotation is resolved here
from pydantic import ValidationError
from shellpga.api.schemas import BuildRequest, MeshFormat, ModelInfo, Scope
from shellpga.service.builds import build_options
from shellpga.service.db import Database, JobRow, utcnow
from shellpga.service.errors import Conflict, Forbidden, InvalidId, NotAcceptable, NotFound
from shellpga.service.jobs import JobManager
from shellpga.service.meshes import negotiate, safe_name
from shellpga.service.metrics import Metrics
from shellpga.service.security import KeyRing, authorize
from shellpga.service.settings import Settings, is_loopback


def _manager(tmp_path, **kw):
    db = Database(f"sqlite:///{tmp_path / 'jobs.db'}")
    db.create_all()
    jobs = JobManager(db, Metrics(), **kw)
    jobs.register("build", lambda ctx: {})
    jobs.register("once", lambda ctx: {}, resumable=False)
    return db, jobs


def _add(db, job_id, kind, state, attempts, cancel=False):
    now = utcnow()
    with db.session() as s:
        s.add(
            JobRow(
                id=job_id,
                kind=kind,
                state=state,
                stage="mean",
                progress=0.4,
                params={},
                attempts=attempts,
                cancel_requested=cancel,
                created=now,
                updated=now,
            )
        )
        s.commit()


def _state(db, job_id):
    with db.session() as s:
        row = s.get(JobRow, job_id)
        return row.state, row.error, row.stage


def test_recovery_policy(tmp_path):
    db, jobs = _manager(tmp_path, max_attempts=2)
    _add(db, "a" * 32, "build", "running", 1)  # crashed once: resumed
    _add(db, "b" * 32, "build", "running", 2)  # crashed twice: failed
    _add(db, "c" * 32, "build", "queued", 0)  # never started: resumed
    _add(db, "d" * 32, "build", "running", 1, cancel=True)  # cancel requested: cancelled
    _add(db, "e" * 32, "once", "running", 1)  # not resumable: failed
    _add(db, "f" * 32, "gone", "queued", 0)  # no runner any more: failed
    _add(db, "0" * 32, "build", "succeeded", 1)  # finished: untouched
    summary = jobs.recover()
    assert summary == {"resumed": 2, "failed": 3, "cancelled": 1}
    assert _state(db, "a" * 32)[0] == "queued" and "resumed" in _state(db, "a" * 32)[2]
    assert _state(db, "c" * 32)[0] == "queued"
    state, error, _ = _state(db, "b" * 32)
    assert state == "failed" and "2 times" in error and "not resumed again" in error
    assert _state(db, "d" * 32)[0] == "cancelled"
    assert _state(db, "e" * 32)[:2] == (
        "failed",
        "the server restarted while the job was running; submit it again",
    )
    assert _state(db, "f" * 32)[0] == "failed"
    assert _state(db, "0" * 32)[0] == "succeeded"
    jobs.start()
    for job_id in ("a" * 32, "c" * 32):
        for _ in range(200):
            if _state(db, job_id)[0] == "succeeded":
                break
            import time

            time.sleep(0.02)
        assert _state(db, job_id)[0] == "succeeded"
    jobs.shutdown(1.0)


def test_recovery_without_resume_fails_everything(tmp_path):
    db, jobs = _manager(tmp_path, resume=False)
    _add(db, "a" * 32, "build", "running", 1)
    _add(db, "c" * 32, "build", "queued", 0)
    assert jobs.recover() == {"resumed": 0, "failed": 2, "cancelled": 0}
    assert "queued" in _state(db, "c" * 32)[1]


def test_failing_runner_reports_without_internals(tmp_path):
    from shellpga.core.errors import ConvergenceError

    db, jobs = _manager(tmp_path)

    def boom(ctx):
        raise KeyError("/secret/internal/path")

    def diverge(ctx):
        ctx.progress("mean", 0.3)
        raise ConvergenceError("Newton stopped after 200 iterations")

    jobs.register("boom", boom)
    jobs.register("diverge", diverge)
    jobs.start()
    a = jobs.submit("boom", {})["id"]
    b = jobs.submit("diverge", {})["id"]
    import time

    for _ in range(200):
        if _state(db, a)[0] == "failed" and _state(db, b)[0] == "failed":
            break
        time.sleep(0.02)
    state, error, _ = _state(db, a)
    assert state == "failed" and "KeyError" in error and "/secret" not in error
    state, error, stage = _state(db, b)
    assert state == "failed" and error.startswith("solver error: Newton stopped")
    assert stage == "mean"  # where it stopped
    jobs.shutdown(1.0)


def test_build_options_of_job_parameters():
    """A build request's fields become the job's parameters, and those the core's options; a job
    queued before modes_by existed builds eq. 11's modes."""
    params = BuildRequest(dataset_id="a" * 32, K=2, J=2, modes_by="vertex").model_dump()
    options = build_options(params)
    assert (options.K, options.J, options.modes_by) == (2, 2, "vertex")
    params.pop("modes_by")
    assert build_options(params).modes_by == "energy"
    with pytest.raises(ValidationError, match="modes_by"):
        BuildRequest(dataset_id="a" * 32, modes_by="euclid")


def test_settings_parse_keys_and_defaults(tmp_path, monkeypatch):
    for key in [k for k in __import__("os").environ if k.startswith("SHELLPGA_")]:
        monkeypatch.delenv(key)
    s = Settings()
    assert s.host == "127.0.0.1" and s.port == 8000 and s.demo is True
    assert s.db_url.startswith("sqlite:///") and s.db_url.endswith("shellpga.db")
    assert not s.auth_enabled and s.loopback_only
    monkeypatch.setenv("SHELLPGA_API_KEYS", '{"abcdefgh1": ["read"], "abcdefgh2": ["admin"]}')
    monkeypatch.setenv("SHELLPGA_PORT", "9001")
    monkeypatch.setenv("SHELLPGA_DATA_DIR", str(tmp_path))
    s = Settings()
    assert s.api_keys == {"abcdefgh1": [Scope.read], "abcdefgh2": [Scope.admin]}
    assert s.port == 9001 and s.data_dir == tmp_path
    assert "abcdefgh" not in repr(s)  # keys never in a repr
    assert Settings(port=9002).port == 9002  # arguments (CLI flags) win over the environment
    monkeypatch.setenv("SHELLPGA_API_KEYS", "abcdefgh1:read+fit, abcdefgh2:admin")
    assert Settings().api_keys == {"abcdefgh1": [Scope.read, Scope.fit], "abcdefgh2": [Scope.admin]}
    for bad, word in (
        ("short:read", "8 characters"),
        ("abcdefgh1:", "scope"),
        ("abcdefgh1:root", "'read'"),
    ):
        monkeypatch.setenv("SHELLPGA_API_KEYS", bad)
        with pytest.raises(ValidationError, match=word):
            Settings()


def test_loopback():
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2", "[::1]"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "192.168.1.2", "example.org", ""):
        assert not is_loopback(host), host


def test_authorize_remote_and_scopes():
    class S:
        keys = KeyRing({})

    assert authorize(S, None, "127.0.0.1", Scope.admin).key == "local"
    with pytest.raises(Forbidden, match="own machine"):
        authorize(S, None, "10.0.0.7", Scope.read)
    S.keys = KeyRing(
        {"readerkey": [Scope.read], "sha256:" + hashlib.sha256(b"fitterkey").hexdigest(): ["fit"]}
    )
    assert Scope.read in authorize(S, "fitterkey", "10.0.0.7", Scope.read).scopes
    assert authorize(S, "fitterkey", "10.0.0.7", Scope.fit).key != "fitterkey"
    with pytest.raises(Forbidden, match="'fit'"):
        authorize(S, "readerkey", "10.0.0.7", Scope.fit)


def test_negotiation():
    assert negotiate(None, None) is MeshFormat.ply
    assert negotiate(MeshFormat.obj, "model/gltf-binary") is MeshFormat.obj
    assert negotiate(None, "model/obj;q=0.5, model/gltf-binary;q=0.9") is MeshFormat.glb
    assert negotiate(None, "text/html, */*;q=0.1") is MeshFormat.ply
    assert negotiate(None, "application/json") is MeshFormat.json
    with pytest.raises(NotAcceptable):
        negotiate(None, "text/html, image/png")
    with pytest.raises(NotAcceptable):
        negotiate(None, "model/obj;q=0")
    assert safe_name("../../etc/passwd", "x") == "passwd"
    assert safe_name("C:\\Users\\me\\a b.ply", "x") == "a_b.ply"
    assert safe_name("...", "fallback") == "fallback"


def _tiny_model(name="tubes"):
    import numpy as np
    from shellpga.core import ShapeModel

    z = np.zeros
    return ShapeModel(
        faces=z((1, 3), np.int64),
        coarse_faces=z((1, 3), np.int64),
        kept=np.arange(3),
        energy_params={"mu": 1.0, "lam": 1.0, "eta": 1e-3},
        K=1,
        inputs=z((2, 3, 3)),
        weights=np.full(2, 0.5),
        arms=z((2, 2, 3, 3)),
        mean=z((3, 3)),
        gram=z((2, 2)),
        eigenvalues=z(2),
        eigenvectors=np.eye(2),
        variations_coarse=z((1, 3, 3)),
        reflections_coarse=z((1, 3, 3)),
        variations=z((1, 3, 3)),
        reflections=z((1, 3, 3)),
        name=name,
    )


def test_registry_names():
    from shellpga.service.registry import ModelRegistry

    tube_model = _tiny_model()
    reg = ModelRegistry()
    reg.add("a" * 64, tube_model)
    assert reg.resolve("tubes") == "a" * 64 and reg.get("a" * 64).model is tube_model
    reg.add("b" * 64, tube_model)
    with pytest.raises(Conflict, match="2 models"):
        reg.resolve("tubes")
    with pytest.raises(NotFound):
        reg.resolve("c" * 64)
    with pytest.raises(InvalidId):
        reg.resolve("../tubes")


def test_one_server_per_data_directory(tmp_path):
    from shellpga.service.store import DataDirInUse, Store

    first, second = Store(tmp_path), Store(tmp_path)
    first.lock()
    with pytest.raises(DataDirInUse, match="another shellpga server"):
        second.lock()
    first.unlock()
    second.lock()  # free again once the holder lets go (or ends)
    second.unlock()


def test_catalog_reconciles_store_and_rows(tmp_path):
    from types import SimpleNamespace

    from shellpga.service.catalog import (
        EARLIER_QUARANTINE,
        load_models,
        model_info,
        register_model,
    )
    from shellpga.service.db import ModelRow
    from shellpga.service.registry import ModelRegistry
    from shellpga.service.store import Store

    def services():
        db = Database(f"sqlite:///{tmp_path / 'db.sqlite'}")
        db.create_all()
        return SimpleNamespace(
            db=db, store=Store(tmp_path / "data"), registry=ModelRegistry(), metrics=Metrics()
        )

    s = services()
    s.store.init()
    kept = register_model(s, _tiny_model("kept"), source="upload")  # file and row
    orphan, _ = s.store.put_model(_tiny_model("orphan"))  # file only: a crash before the row
    lost = register_model(s, _tiny_model("lost"), source="upload")
    s.store.model_path(lost.id).unlink()  # row only: its file vanished
    s.store.model_path("d" * 64).write_bytes(b"junk")  # a damaged file
    ModelInfo(**model_info(kept))  # no variance: compactness null, still a valid response

    fresh = services()
    assert load_models(fresh) == {
        "loaded": 1,
        "dropped": 1,
        "recovered": 1,
        "damaged": 1,
        "renamed": 0,
    }
    assert set(fresh.registry.ids()) == {kept.id, orphan}
    with fresh.db.session() as db:
        assert db.get(ModelRow, orphan).source == "recovered"
        assert db.get(ModelRow, lost.id) is None
    assert (fresh.store.models_dir / "damaged" / f"{'d' * 64}.spga").exists()
    [entry] = fresh.quarantined
    assert entry["id"] == "d" * 64 and "cannot be loaded" in entry["reason"]
    # a later start still reports it (as moved aside before) until an operator removes it
    again = services()
    load_models(again)
    assert [q["id"] for q in again.quarantined] == ["d" * 64]
    assert again.quarantined[0]["reason"] == EARLIER_QUARANTINE


def test_websocket_scopes():
    from types import SimpleNamespace

    from fastapi import Depends, FastAPI
    from fastapi.testclient import TestClient
    from shellpga.service.security import require_websocket
    from starlette.websockets import WebSocketDisconnect

    app = FastAPI()
    app.state.services = SimpleNamespace(
        keys=KeyRing({"fitterkey": ["fit"], "readerkey": ["read"]})
    )

    @app.websocket("/ws")
    async def ws(websocket: WebSocket, who=Depends(require_websocket(Scope.fit))):
        await websocket.accept()
        await websocket.send_json({"key": who.key})
        await websocket.close()

    client = TestClient(app)
    with client.websocket_connect("/ws", headers={"Authorization": "Bearer fitterkey"}) as c:
        assert c.receive_json()["key"]
    with client.websocket_connect("/ws?token=fitterkey") as c:
        assert c.receive_json()["key"]
    for kwargs, word in (
        ({}, "missing API key"),
        ({"headers": {"Authorization": "Bearer nope"}}, "invalid API key"),
        ({"headers": {"Authorization": "Bearer readerkey"}}, "'fit' scope"),
    ):
        with pytest.raises(WebSocketDisconnect) as info:
            with client.websocket_connect("/ws", **kwargs) as c:
                c.receive_json()
        assert info.value.code == 1008 and word in info.value.reason


def test_readiness_tells_starting_degraded_and_ready_apart(tmp_path):
    """/readyz as a load balancer (the status code) and a person (`status`, `degraded`) read it:
    503 while starting; 200 "degraded" with demo_building while the demo model is built, and
    demo_failed after its build failed; 200 "ready" once it is there or when the demo is off.
    `?strict=true` answers 503 while degraded."""
    from types import SimpleNamespace

    from fastapi import FastAPI
    from fastapi.testclient import TestClient
    from shellpga.service.db import ModelRow
    from shellpga.service.deps import get_services
    from shellpga.service.routers import health

    db, jobs = _manager(tmp_path)
    services = SimpleNamespace(
        ready=False,
        db=db,
        jobs=jobs,
        registry=[],
        keys=SimpleNamespace(enabled=False),
        settings=SimpleNamespace(demo=True),
        quarantined=[],
    )
    app = FastAPI()
    app.include_router(health.router)
    app.dependency_overrides[get_services] = lambda: services
    client = TestClient(app)

    def get(strict=False):
        r = client.get("/readyz", params={"strict": "true"} if strict else None)
        return r.status_code, r.json()

    code, body = get()
    assert code == 503 and body["code"] == "not_ready" and "starting" in body["detail"]

    services.ready = True
    _add(db, "d" * 32, "build", "running", 1)
    with db.session() as s:
        s.get(JobRow, "d" * 32).source = "demo"
        s.commit()
    code, body = get()
    assert code == 200, body
    assert body["status"] == "degraded" and body["degraded"] == ["demo_building"]
    assert body["demo"] == {"state": "building", "job_id": "d" * 32, "model_id": None}
    code, body = get(strict=True)
    assert code == 503 and body == {
        "detail": "degraded: the demo model is being built",
        "code": "not_ready",
    }

    with db.session() as s:
        s.get(JobRow, "d" * 32).state = "failed"
        s.commit()
    code, body = get()
    assert (code, body["status"], body["degraded"]) == (200, "degraded", ["demo_failed"])

    with db.session() as s:
        s.add(
            ModelRow(
                id="e" * 64,
                name="demo-tubes",
                n=5,
                vertices=192,
                coarse_vertices=120,
                K=2,
                J=2,
                source="demo",
                bytes=1,
                info={},
            )
        )
        s.commit()
    for strict in (False, True):
        code, body = get(strict)
        assert (code, body["status"], body["degraded"]) == (200, "ready", []), body
        assert body["demo"]["state"] == "ready"

    services.settings.demo = False
    code, body = get()
    assert (code, body["status"], body["demo"]["state"]) == (200, "ready", "off")

    # a model file quarantined at start: degraded, listed, and strict says why
    damaged = {"id": "f" * 64, "file": "/data/models/damaged/x.spga", "reason": "cannot be loaded"}
    services.quarantined = [damaged]
    code, body = get()
    assert (code, body["status"], body["degraded"]) == (200, "degraded", ["models_quarantined"])
    assert body["quarantined"] == [damaged]
    code, body = get(strict=True)
    assert code == 503 and "moved aside" in body["detail"]


def test_log_redaction_hides_tokens_in_paths():
    import logging

    from shellpga.service.log_redaction import RedactTokens, redact_tokens

    assert redact_tokens("/v1/fits/a/stream?token=k1") == "/v1/fits/a/stream?token=<redacted>"
    assert redact_tokens("/x?a=1&token=k2&b=2") == "/x?a=1&token=<redacted>&b=2"
    assert redact_tokens("/v1/models?limit=3") == "/v1/models?limit=3"
    record = logging.LogRecord(
        "uvicorn.error",
        logging.INFO,
        __file__,
        1,
        '%s - "WebSocket %s" [accepted]',
        (("127.0.0.1", 5), "/v1/fits/s/stream?token=secret-key"),
        None,
    )
    assert RedactTokens().filter(record)
    assert "secret-key" not in record.getMessage() and "<redacted>" in record.getMessage()


def test_keys_are_compared_in_constant_time(monkeypatch):
    """Every configured key is compared, with hmac.compare_digest on SHA-256 digests, whether or
    not an earlier one matched (no early exit that would time which key it was)."""
    import hmac

    from shellpga.service import security

    calls, compare = [], hmac.compare_digest

    def spy(a, b):
        calls.append((len(a), len(b)))
        return compare(a, b)

    monkeypatch.setattr(security.hmac, "compare_digest", spy)
    ring = security.KeyRing({"first-key-0001": ["read"], "second-key-002": ["fit"]})
    assert ring.authenticate("first-key-0001") is not None
    assert ring.authenticate("no-such-key-00") is None
    assert calls == [(32, 32)] * 4  # both keys, both times
