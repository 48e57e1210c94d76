"""Models over HTTP: a build as a job watched by polling and SSE, metadata, the mean and
principal-geodesic samples as meshes, the .spga file down and up, bad input on every route."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import trimesh
from shellpga.core import FORMAT_VERSION, load_mesh, model_digest, reference_length

from .helpers import BUILD, assert_problem, npz_bytes, tube_shapes

STAGES = ["decimation", "mean", "variations", "prolongation"]


def test_build_job_progress(built, dataset):
    job, polls, events = built["job"], built["polls"], built["events"]
    assert built["accepted"]["state"] == "queued"
    assert built["location"] == f"/v1/jobs/{job['id']}" == built["accepted"]["href"]
    assert job["state"] == "succeeded" and job["progress"] == 1.0 and job["error"] is None
    assert job["kind"] == "build" and job["dataset_id"] == dataset["id"]
    assert job["params"]["K"] == BUILD["K"] and job["params"]["name"] == "tubes"
    assert job["attempts"] == 1 and job["started"] and job["finished"]
    assert len(job["model_id"]) == 64

    # polling saw it running, with progress in [0, 1], never decreasing
    states = [p["state"] for p in polls]
    assert "running" in states
    running = [p["progress"] for p in polls if p["state"] == "running"]
    assert all(0.0 <= p <= 1.0 for p in running)
    assert running == sorted(running)

    # the event stream: progress events through the stages, then one end event
    kinds = [e for e, _ in events]
    assert kinds[-1] == "end" and kinds.count("end") == 1
    assert set(kinds[:-1]) == {"progress"}
    final = events[-1][1]
    assert final["state"] == "succeeded" and final["model_id"] == job["model_id"]
    progress = [d["progress"] for e, d in events if e == "progress" and d["state"] == "running"]
    assert progress == sorted(progress) and len(progress) >= 4
    seen = [d["stage"] for _, d in events]
    for stage in STAGES[1:]:  # decimation (0.1 s) may be over before the stream connects
        assert stage in seen, (stage, seen)
    assert [s for s in seen if s in STAGES] == sorted(
        (s for s in seen if s in STAGES), key=STAGES.index
    )


def test_finished_job_events_end_at_once(client, built):
    from .helpers import read_events

    events = read_events(client, f"/v1/jobs/{built['job']['id']}/events", timeout=10)
    assert [e for e, _ in events] == ["end"]
    assert events[0][1]["state"] == "succeeded"


def test_model_metadata(client, built, model):
    mid = built["model_id"]
    info = client.get(f"/v1/models/{mid}").json()
    shapes, faces = tube_shapes()
    assert info["id"] == mid == model_digest(model)
    assert info["name"] == "tubes" and info["source"] == "build"
    assert (info["n"], info["vertices"], info["faces"]) == (5, shapes.shape[1], faces.shape[0])
    assert info["coarse_vertices"] == model.coarse_vertices <= BUILD["coarse_vertices"]
    assert (info["K"], info["J"]) == (BUILD["K"], BUILD["J"])
    np.testing.assert_allclose(info["eigenvalues"], model.eigenvalues, rtol=0, atol=0)
    assert len(info["compactness"]) == 5 and info["compactness"][-1] == pytest.approx(1.0)
    # the unit of length: sqrt of the meshes' mean area (the default), as the model records it
    unit = reference_length(shapes, faces)
    assert info["energy_params"] == pytest.approx(
        {"mu": 1.0, "lam": 1.0, "eta": 1e-3, "length_scale": unit}, rel=1e-14
    )
    assert info["parameters"]["coarse_vertices_target"] == BUILD["coarse_vertices"]
    assert info["parameters"]["modes_by"] == "energy"
    assert set(info["stats"]["seconds"]) >= set(STAGES) | {"total"}
    assert info["job_id"] == built["job"]["id"] and info["format_version"] == FORMAT_VERSION
    listed = client.get("/v1/models").json()["models"]
    assert mid in [m["id"] for m in listed]
    # a unique name works as the id
    assert client.get("/v1/models/tubes").json()["id"] == mid


def test_mean_as_meshes(client, built, model):
    mid = built["model_id"]
    r = client.get(f"/v1/models/{mid}/mean?format=ply")
    assert r.status_code == 200 and r.headers["content-type"] == "application/ply"
    mean = load_mesh(io.BytesIO(r.content), "ply")
    np.testing.assert_array_equal(mean.vertices, model.mean)  # float64, bit for bit
    np.testing.assert_array_equal(mean.faces, model.faces)
    # content negotiation
    r = client.get(f"/v1/models/{mid}/mean", headers={"Accept": "model/obj"})
    assert r.headers["content-type"].startswith("model/obj")
    obj = load_mesh(io.BytesIO(r.content), "obj")
    np.testing.assert_allclose(obj.vertices, model.mean, rtol=0, atol=1e-14)
    r = client.get(
        f"/v1/models/{mid}/mean", headers={"Accept": "text/html;q=0.9, model/gltf-binary"}
    )
    assert r.headers["content-type"] == "model/gltf-binary"
    glb = trimesh.load(io.BytesIO(r.content), file_type="glb", force="mesh", process=False)
    assert len(glb.vertices) == model.vertices and len(glb.faces) == len(model.faces)
    r = client.get(f"/v1/models/{mid}/mean?format=json")
    np.testing.assert_array_equal(np.asarray(r.json()["vertices"]), model.mean)
    r = client.get(f"/v1/models/{mid}/mean", headers={"Accept": "*/*"})
    assert r.headers["content-type"] == "application/ply"
    assert_problem(
        client.get(f"/v1/models/{mid}/mean", headers={"Accept": "image/png"}), 406, "image/png"
    )
    assert_problem(client.get(f"/v1/models/{mid}/mean?format=jpeg"), 422, "format")


def test_variations_sample_principal_geodesics(client, built, model):
    mid = built["model_id"]

    def sample(j, t):
        r = client.get(f"/v1/models/{mid}/variations/{j}?t={t}&format=ply")
        assert r.status_code == 200, r.text
        return load_mesh(io.BytesIO(r.content), "ply").vertices

    np.testing.assert_array_equal(sample(1, 1.0), model.variations[0])
    np.testing.assert_array_equal(sample(2, -1.0), model.reflections[1])
    np.testing.assert_array_equal(sample(2, 0.0), model.mean)
    half = sample(1, 0.5)
    assert np.all(np.isfinite(half)) and half.shape == model.mean.shape
    d_mean = np.linalg.norm(half - model.mean)
    d_p1 = np.linalg.norm(half - model.variations[0])
    assert d_mean > 0 and d_p1 > 0
    beyond = sample(1, 1.3)  # extrapolation by shooting
    assert np.all(np.isfinite(beyond))
    for path, word in (
        (f"/v1/models/{mid}/variations/0", "[1, 2]"),
        (f"/v1/models/{mid}/variations/3?t=0.5", "[1, 2]"),
        (f"/v1/models/{mid}/variations/1?t=nan", "finite"),
        (f"/v1/models/{mid}/variations/1?t=inf", "t"),
        (f"/v1/models/{mid}/variations/1?t=100", "less than or equal"),
        (f"/v1/models/{mid}/variations/one", "j"),
    ):
        assert_problem(client.get(path), 422, word)


def test_model_file_round_trip(client, built, model_file):
    mid = built["model_id"]
    r = client.get(f"/v1/models/{mid}/file")
    assert r.headers["etag"] == f'"{mid}"'
    assert "tubes.spga" in r.headers["content-disposition"]
    # uploading the server's own model changes nothing: same id, same single model
    r = client.post("/v1/models/upload", files={"file": ("copy.spga", model_file)})
    assert r.status_code == 201, r.text
    assert r.json()["id"] == mid
    assert [m["id"] for m in client.get("/v1/models").json()["models"]].count(mid) == 1


def _rewrite(data: bytes, *, edit_meta=None, flip_at=None) -> bytes:
    """A copy of a model file with metadata edited (checksums recomputed), or a byte flipped."""
    from shellpga.core.model import model_file as mf

    if flip_at is not None:
        b = bytearray(data)
        b[flip_at] ^= 0x40
        return bytes(b)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d) / "a.spga", Path(d) / "b.spga"
        src.write_bytes(data)
        meta = mf.read_model_metadata(src)
        with np.load(src, allow_pickle=False) as npz:
            arrays = {f"{k}.npy": npz[k] for k in npz.files if k != "metadata.json"}
        edit_meta(meta)
        meta["content_sha256"] = mf._content_digest(meta)
        mf._write_container(dst, meta, arrays)
        return dst.read_bytes()


def test_bad_model_uploads(client, server, model_file):
    before = client.get("/v1/models").json()["models"]
    with zipfile.ZipFile(io.BytesIO(model_file)) as zf:
        mean_offset = zf.getinfo("mean.npy").header_offset + 200
    cases = [
        (b"definitely not a model", "not a shellpga model file", "model_file_error"),
        (model_file[: len(model_file) // 2], "trunc", "model_file_error"),
        (_rewrite(model_file, flip_at=mean_offset), "mean", "model_file_error"),
        (
            _rewrite(model_file, edit_meta=lambda m: m.update(format_version=FORMAT_VERSION + 1)),
            f"format version {FORMAT_VERSION + 1}",
            "model_version_error",
        ),
        (npz_bytes(vertices=np.zeros((2, 3))), "not a shellpga model file", "model_file_error"),
    ]
    for data, word, code in cases:
        r = client.post("/v1/models/upload", files={"file": ("bad.spga", data)})
        body = assert_problem(r, 422, word, code=code)
        assert str(server.data_dir) not in body["detail"]  # no server paths in messages
        assert "bad.spga" in body["detail"]
    assert_problem(client.post("/v1/models/upload"), 422, "file")
    assert client.get("/v1/models").json()["models"] == before
    assert client.get("/healthz").status_code == 200


def test_bad_build_requests(client, dataset):
    ds = dataset["id"]
    one = client.post(
        "/v1/datasets",
        files={
            "files": ("one.npz", npz_bytes(vertices=tube_shapes()[0][:1], faces=tube_shapes()[1]))
        },
    ).json()
    jobs_before = len(client.get("/v1/jobs").json()["jobs"])
    cases = [
        ({"dataset_id": "0" * 32, **BUILD}, 404, "no dataset"),
        ({"dataset_id": "../../etc/passwd", **BUILD}, 422, "dataset id"),
        ({**BUILD}, 422, "dataset_id"),
        ({"dataset_id": ds, **BUILD, "K": 0}, 422, "body.K"),
        ({"dataset_id": ds, **BUILD, "K": 2.5}, 422, "body.K"),
        ({"dataset_id": ds, **BUILD, "J": 0}, 422, "body.J"),
        ({"dataset_id": ds, **BUILD, "J": 5}, 422, "J must be an integer in [1, 4]"),
        ({"dataset_id": ds, "K": 2, "J": 2, "variance": 0.9}, 422, "not both"),
        ({"dataset_id": ds, "K": 2, "variance": 1.5}, 422, "variance"),
        ({"dataset_id": ds, **BUILD, "coarse_vertices": 2}, 422, "coarse_vertices"),
        ({"dataset_id": ds, **BUILD, "mu": -1}, 422, "mu"),
        ({"dataset_id": ds, **BUILD, "eta": -1e-3}, 422, "eta"),
        ({"dataset_id": ds, **BUILD, "tol": 0}, 422, "tol"),
        ({"dataset_id": ds, **BUILD, "modes_by": "euclid"}, 422, "modes_by"),
        ({"dataset_id": ds, **BUILD, "name": "../x"}, 422, "name"),
        ({"dataset_id": ds, **BUILD, "k": 2}, 422, "body.k: unknown field"),
        ({"dataset_id": one["id"], "K": 2}, 422, "at least 2"),
    ]
    for body, status, word in cases:
        assert_problem(client.post("/v1/models", json=body), status, word)
    for raw, word in (
        (json.dumps({"dataset_id": ds, **BUILD}).replace("120", "NaN"), "coarse_vertices"),
        ('{"dataset_id": ', "invalid json"),
        (json.dumps({"dataset_id": ds, "mu": 1}).replace("1}", "Infinity}"), "mu"),
    ):
        r = client.post("/v1/models", content=raw, headers={"Content-Type": "application/json"})
        assert_problem(r, 422, word)
    assert len(client.get("/v1/jobs").json()["jobs"]) == jobs_before  # nothing queued
    client.delete(f"/v1/datasets/{one['id']}")


@pytest.mark.parametrize(
    "ref, status",
    [
        ("f" * 64, 404),
        ("no-such-model", 404),
        ("x" * 65, 422),
        ("%2e%2e", 422),
        ("..%2F..%2Fmodels", 404),
        ("a b", 422),
    ],
)
def test_unknown_and_malformed_model_ids(client, ref, status):
    for method, suffix in (
        ("GET", ""),
        ("DELETE", ""),
        ("GET", "/mean"),
        ("GET", "/variations/1"),
        ("GET", "/file"),
    ):
        r = client.request(method, f"/v1/models/{ref}{suffix}")
        assert r.status_code == status, (method, ref, suffix, r.text)
        assert r.json()["detail"]


def test_delete_and_restore_a_model(client, built, model_file):
    mid = built["model_id"]
    assert client.delete(f"/v1/models/{mid}").status_code == 204
    assert_problem(client.get(f"/v1/models/{mid}"), 404, mid)
    assert_problem(client.get(f"/v1/models/{mid}/mean"), 404, mid)
    assert mid not in [m["id"] for m in client.get("/v1/models").json()["models"]]
    r = client.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)})
    assert r.status_code == 201 and r.json()["id"] == mid and r.json()["source"] == "upload"
    assert client.get(f"/v1/models/{mid}/mean").status_code == 200
