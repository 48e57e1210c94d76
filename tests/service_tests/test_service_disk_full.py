"""The disk full while the service writes (issue 27, faults), on the app in this process (the
`disk_full` fixture of tests/conftest.py makes writes under a folder fail with ENOSPC part-way):
a dataset upload, a model saved by a build job, a model file upload, a sequence file. Each answers
507 insufficient_storage naming the problem (a failed job says so), the files stored before are
unchanged, nothing half written is left in the store, and the server goes on serving; once there
is room again the same request succeeds."""

from __future__ import annotations

import errno
import os

import grpc
import pytest
from fastapi.testclient import TestClient
from shellpga.core.errors import StorageFullError
from shellpga.service.app import create_app
from shellpga.service.errors import core_error_status
from shellpga.service.grpc_api.status import status_of
from shellpga.service.settings import Settings

from .helpers import BUILD, GRID, assert_problem, tube_files, wait_job

FULL = os.strerror(errno.ENOSPC)


@pytest.fixture
def service(tmp_path):
    """(client, store) of a fresh app: no demo, no gRPC, a loopback client (auth off)."""
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, grpc_enabled=False))
    with TestClient(app, client=("127.0.0.1", 50000)) as client:
        yield client, app.state.services.store


def leftovers(store) -> list[str]:
    """What a write in progress leaves: the atomic writer's temporary files, spooled uploads."""
    found = [*store.root.rglob(".*.tmp"), *store.tmp_dir.iterdir()]
    return sorted(str(p.relative_to(store.root)) for p in found)


def files(directory) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def assert_storage_full(r, store) -> None:
    body = assert_problem(r, 507, "insufficient storage", "disk is full", FULL)
    assert body["code"] == "insufficient_storage", body
    assert str(store.root) not in body["detail"], body  # the server's paths stay private


def upload(client, **data):
    return client.post("/v1/datasets", files=tube_files(), data={"name": "tubes", **data})


@pytest.mark.parametrize("where", ["datasets", "tmp"])
def test_a_dataset_upload_on_a_full_disk(service, disk_full, where):
    """`datasets`: the .npz is written (atomically) when the disk fills; `tmp`: the uploaded
    files are being spooled."""
    client, store = service
    r = upload(client)
    assert r.status_code == 201, r.text
    first = r.json()
    before = files(store.datasets_dir)

    with disk_full(store.datasets_dir if where == "datasets" else store.tmp_dir):
        assert_storage_full(upload(client, name="second"), store)
        assert client.get("/readyz").status_code == 200  # serving while the disk is full
    assert files(store.datasets_dir) == before
    assert leftovers(store) == []
    listed = client.get("/v1/datasets").json()["datasets"]
    assert [d["id"] for d in listed] == [first["id"]]  # no row for the failed upload
    r = client.get(f"/v1/datasets/{first['id']}/meshes/0", params={"format": "json"})
    assert r.status_code == 200, r.text

    r = upload(client, name="second")  # room again
    assert r.status_code == 201, r.text
    assert len(client.get("/v1/datasets").json()["datasets"]) == 2


def build(client, dataset_id, name) -> dict:
    r = client.post("/v1/models", json={"dataset_id": dataset_id, **BUILD, "name": name})
    assert r.status_code == 202, r.text
    return wait_job(client, r.json()["job_id"], timeout=600.0)


def test_a_model_save_and_a_model_upload_on_a_full_disk(service, disk_full):
    """A build job whose model file cannot be written fails saying so, the model stored before
    is unchanged and served; an uploaded model file that cannot be spooled is a 507."""
    client, store = service
    r = upload(client)
    assert r.status_code == 201, r.text
    dataset = r.json()["id"]
    job = build(client, dataset, "tubes")
    assert job["state"] == "succeeded", job
    model_id = job["model_id"]
    before = files(store.models_dir)
    assert list(before) == [f"{model_id}.spga"]

    with disk_full(store.models_dir, room=8192):
        job = build(client, dataset, "tubes-2")  # another name: another digest, another file
    assert job["state"] == "failed", job
    assert "insufficient storage" in job["error"] and FULL in job["error"], job
    assert str(store.root) not in job["error"], job
    assert files(store.models_dir) == before
    assert leftovers(store) == []
    assert [m["id"] for m in client.get("/v1/models").json()["models"]] == [model_id]
    r = client.get(f"/v1/models/{model_id}/mean", params={"format": "json"})
    assert r.status_code == 200, r.text

    model_file = client.get(f"/v1/models/{model_id}/file")
    assert model_file.status_code == 200
    sent = {"file": ("tubes.spga", model_file.content, "application/octet-stream")}
    with disk_full(store.tmp_dir):
        assert_storage_full(client.post("/v1/models/upload", files=sent), store)
    assert files(store.models_dir) == before
    assert leftovers(store) == []
    r = client.post("/v1/models/upload", files=sent)
    assert r.status_code == 201 and r.json()["id"] == model_id, r.text

    job = build(client, dataset, "tubes-2")  # room again
    assert job["state"] == "succeeded", job
    assert len(client.get("/v1/models").json()["models"]) == 2
    assert leftovers(store) == []

    # A fit session's sequence file (`?format=npz`, written under tmp/ and sent).
    r = client.post(
        "/v1/fits",
        json={"model_id": model_id, "layout": {"vertex_ids": list(range(0, GRID[0] * 4, 4))}},
    )
    assert r.status_code == 201, r.text
    url = f"/v1/fits/{r.json()['id']}/sequence"
    with disk_full(store.tmp_dir, room=0):
        assert_storage_full(client.get(url, params={"format": "npz"}), store)
    assert leftovers(store) == []
    r = client.get(url, params={"format": "npz"})
    assert r.status_code == 200 and r.content[:2] == b"PK", r.text


def test_a_full_disk_maps_to_507_and_resource_exhausted():
    exc = StorageFullError("cannot write /srv/data/models/x.spga: full", "/srv/data/models/x.spga")
    status, code, detail = core_error_status(exc)
    assert (status, code) == (507, "insufficient_storage")
    assert "x.spga" in detail and "/srv" not in detail
    assert status_of(exc)[0] == grpc.StatusCode.RESOURCE_EXHAUSTED
    raw = OSError(errno.ENOSPC, FULL, "/srv/data/tmp/upload.spga")
    assert status_of(raw)[:1] == (grpc.StatusCode.RESOURCE_EXHAUSTED,)
    assert "/srv" not in status_of(raw)[1] and status_of(raw)[2] == "insufficient_storage"
