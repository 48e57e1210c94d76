"""Restarts: a server killed (SIGKILL) in the middle of the demo build comes back with every
stored dataset and model, and the interrupted job is resumed, not left "running"; a clean stop
(SIGTERM) re-queues what it interrupts; the demo is built once; a damaged model file in the
store is quarantined at start and reported by /readyz, the other models served."""

from __future__ import annotations

import json
import sqlite3
import time

from .helpers import tube_files, wait_job

#: A row's timestamp as SQLAlchemy stores it in SQLite.
STAMP = "2026-01-01 00:00:00.000000"


def _db_job(server, job_id):
    with sqlite3.connect(server.data_dir / "shellpga.db") as db:
        return db.execute(
            "SELECT state, stage, attempts FROM jobs WHERE id = ?", (job_id,)
        ).fetchone()


def _wait_progress(client, job_id, at_least, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        info = client.get(f"/v1/jobs/{job_id}").json()
        if info["state"] == "running" and info["progress"] >= at_least:
            return info
        assert info["state"] in ("queued", "running"), info
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not reach progress {at_least}")


def test_restarts_lose_nothing(make_server, model_file):
    srv = make_server("demo", SHELLPGA_DEMO="1")
    c = srv.client

    # first start: the demo build is queued at once, the server answers meanwhile
    jobs = c.get("/v1/jobs").json()["jobs"]
    assert len(jobs) == 1 and jobs[0]["source"] == "demo" and jobs[0]["kind"] == "build"
    demo_job = jobs[0]["id"]
    # ready for traffic (200), but not all there: the body says so (see test_service_units)
    ready = c.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "degraded", ready.text
    assert ready.json()["degraded"] == ["demo_building"]
    assert ready.json()["demo"]["state"] == "building"
    assert c.get("/readyz", params={"strict": "true"}).status_code == 503
    r = c.get("/v1/models/demo-tubes/mean")
    assert r.status_code == 404 and "still being built" in r.json()["detail"]
    datasets = c.get("/v1/datasets").json()["datasets"]
    assert [d["name"] for d in datasets] == ["demo-tubes"]
    # its tubes come back by the dataset's name while the model builds (README's first examples)
    r = c.get("/v1/datasets/demo-tubes/meshes/3", params={"format": "json"})
    assert r.status_code == 200 and len(r.json()["vertices"]) == datasets[0]["vertices"], r.text

    # data that must survive
    ds = c.post("/v1/datasets", files=tube_files()[:3], data={"name": "kept"}).json()
    up = c.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)}).json()

    # SIGKILL in the middle of the build (its mean stage)
    _wait_progress(c, demo_job, 0.1)
    srv.kill()
    state, _, attempts = _db_job(srv, demo_job)
    assert (state, attempts) == ("running", 1)  # what a crash leaves behind

    srv.start()
    c = srv.client
    job = c.get(f"/v1/jobs/{demo_job}").json()
    assert job["state"] in ("queued", "running"), job
    assert c.get(f"/v1/datasets/{ds['id']}").json() == ds
    assert c.get(f"/v1/models/{up['id']}").json()["id"] == up["id"]
    assert c.get(f"/v1/models/{up['id']}/mean").status_code == 200
    final = wait_job(c, demo_job, timeout=180)
    assert final["state"] == "succeeded" and final["attempts"] == 2, final
    ready = c.get("/readyz", params={"strict": "true"})
    assert ready.status_code == 200 and ready.json()["status"] == "ready", ready.text
    demo = ready.json()["demo"]
    assert demo["state"] == "ready" and demo["model_id"] == final["model_id"]
    r = c.get("/v1/models/demo-tubes/mean?format=ply")
    assert r.status_code == 200 and r.content.startswith(b"ply")
    assert c.get(f"/v1/models/{final['model_id']}").json()["source"] == "demo"

    # a clean stop in the middle of another build re-queues it (not counted as an attempt)
    body = {"dataset_id": ds["id"], "K": 2, "J": 1, "coarse_vertices": 120}
    other = c.post("/v1/models", json=body).json()["job_id"]
    _wait_progress(c, other, 0.05)
    assert srv.stop() in (0, -15)  # uvicorn re-raises SIGTERM after its clean shutdown
    assert "Application shutdown complete" in srv.log()
    state, stage, attempts = _db_job(srv, other)
    assert (state, attempts) == ("queued", 0) and "shutdown" in stage

    # a truncated model file left in the store: quarantined at the next start, the rest served
    damaged = "e" * 64
    (srv.data_dir / "models" / f"{damaged}.spga").write_bytes(model_file[: len(model_file) // 2])

    # next start: the build is resumed (then cancelled here, to save time); no second demo
    srv.start()
    c = srv.client
    ready = c.get("/readyz").json()
    assert ready["status"] == "degraded" and "models_quarantined" in ready["degraded"], ready
    [entry] = ready["quarantined"]
    assert entry["id"] == damaged and "cannot be loaded" in entry["reason"], entry
    assert entry["file"].endswith(f"models/damaged/{damaged}.spga")
    assert c.get(f"/v1/models/{damaged}").status_code == 404
    info = wait_job(c, other, states={"running"}, timeout=30)
    assert info["attempts"] == 1
    assert c.delete(f"/v1/jobs/{other}").status_code in (200, 202)
    assert wait_job(c, other, timeout=60)["state"] == "cancelled"
    jobs = c.get("/v1/jobs").json()["jobs"]
    assert [j["id"] for j in jobs if j["source"] == "demo"] == [demo_job]
    ids = {m["id"] for m in c.get("/v1/models").json()["models"]}
    assert ids == {up["id"], final["model_id"]}
    assert c.get(f"/v1/models/{up['id']}/mean").status_code == 200
    assert {d["id"] for d in c.get("/v1/datasets").json()["datasets"]} >= {ds["id"]}


def test_a_store_filed_under_the_earlier_digest_is_rekeyed(make_server, model_file):
    """A store written by a release whose model digest covered the build stats: at start the
    model file is renamed to its digest now, and its row, a build job and its result that name
    it and a fit session on it follow; the model serves under the new id only."""
    from shellpga.core import earlier_model_digest, load_model

    srv = make_server("rekey")
    c = srv.client
    up = c.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)})
    assert up.status_code == 201, up.text
    new_id = up.json()["id"]
    body = {"model_id": new_id, "layout": {"vertex_ids": [0, 5, 17, 40]}, "gamma": 1.0}
    session = c.post("/v1/fits", json=body)
    assert session.status_code == 201, session.text
    sid = session.json()["id"]
    srv.stop()

    # what the earlier release left: the same file under its earlier digest, rows keyed by it
    models = srv.data_dir / "models"
    old_id = earlier_model_digest(load_model(models / f"{new_id}.spga"))
    assert old_id != new_id
    (models / f"{new_id}.spga").rename(models / f"{old_id}.spga")
    job_id = "ab" * 16
    with sqlite3.connect(srv.data_dir / "shellpga.db") as db:
        db.execute("UPDATE models SET id = ? WHERE id = ?", (old_id, new_id))
        db.execute("UPDATE fit_sessions SET model_id = ? WHERE id = ?", (old_id, sid))
        db.execute(
            "INSERT INTO jobs (id, kind, state, stage, progress, params, model_id, result, "
            "cancel_requested, attempts, source, created, updated) VALUES (?, 'build', "
            "'succeeded', 'done', 1.0, '{}', ?, ?, 0, 1, 'api', ?, ?)",
            (job_id, old_id, json.dumps({"model_id": old_id, "seconds": 1.0}), *[STAMP] * 2),
        )

    c = srv.start().client
    assert sorted(p.name for p in models.glob("*.spga")) == [f"{new_id}.spga"]
    assert [m["id"] for m in c.get("/v1/models").json()["models"]] == [new_id]
    assert c.get(f"/v1/models/{new_id}").status_code == 200
    assert c.get(f"/v1/models/{old_id}").status_code == 404
    assert c.get(f"/v1/fits/{sid}").json()["model_id"] == new_id
    job = c.get(f"/v1/jobs/{job_id}").json()
    assert job["model_id"] == new_id and job["result"]["model_id"] == new_id, job
    ready = c.get("/readyz").json()
    assert "models_quarantined" not in ready.get("degraded", []), ready
    # a second start finds nothing to rename
    srv.stop()
    c = srv.start().client
    assert [m["id"] for m in c.get("/v1/models").json()["models"]] == [new_id]
