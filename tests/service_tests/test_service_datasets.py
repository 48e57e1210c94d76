"""Datasets over HTTP: uploads of mesh files and .npz, validation of every kind of bad input."""

from __future__ import annotations

import io

import numpy as np
import pytest
from shellpga.core import load_mesh

from .helpers import (
    UPLOAD_LIMIT,
    assert_problem,
    mesh_bytes,
    npz_bytes,
    tube_files,
    tube_shapes,
)


def test_upload_mesh_files(client, dataset):
    shapes, faces = tube_shapes()
    assert dataset["n"] == 5
    assert dataset["vertices"] == shapes.shape[1]
    assert dataset["faces"] == faces.shape[0]
    assert dataset["name"] == "tubes"
    assert dataset["files"] == [f"tube{i}.ply" for i in range(5)]
    assert len(dataset["id"]) == 32
    assert client.get(f"/v1/datasets/{dataset['id']}").json() == dataset
    listed = client.get("/v1/datasets").json()["datasets"]
    assert dataset["id"] in [d["id"] for d in listed]
    # a stored mesh comes back exactly (binary float64 PLY)
    r = client.get(f"/v1/datasets/{dataset['id']}/meshes/3?format=ply")
    assert r.status_code == 200
    back = load_mesh(io.BytesIO(r.content), "ply")
    np.testing.assert_array_equal(back.vertices, shapes[3])
    np.testing.assert_array_equal(back.faces, faces)


@pytest.mark.parametrize("fmt", ["obj", "off", "stl", "ply.gz"])
def test_upload_other_formats(client, fmt):
    shapes, faces = tube_shapes()
    r = client.post("/v1/datasets", files=tube_files(fmt=fmt)[:3])
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["n"], body["vertices"], body["faces"]) == (3, shapes.shape[1], faces.shape[0])
    assert body["name"] == "tube0"
    assert client.delete(f"/v1/datasets/{body['id']}").status_code == 204


def test_upload_npz_and_delete(client):
    shapes, faces = tube_shapes()
    r = client.post(
        "/v1/datasets", files={"files": ("set.npz", npz_bytes(vertices=shapes, faces=faces))}
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["n"], body["vertices"]) == (5, shapes.shape[1])
    assert body["files"] == [f"set.npz[{i}]" for i in range(5)]
    r = client.get(f"/v1/datasets/{body['id']}/meshes/4?format=json")
    np.testing.assert_array_equal(np.asarray(r.json()["vertices"]), shapes[4])
    assert client.delete(f"/v1/datasets/{body['id']}").status_code == 204
    assert_problem(client.get(f"/v1/datasets/{body['id']}"), 404, body["id"])
    assert_problem(client.delete(f"/v1/datasets/{body['id']}"), 404, body["id"])


def _bad_uploads():
    shapes, faces = tube_shapes()
    other, other_faces = tube_shapes(grid=(12, 15))
    permuted = faces[::-1].copy()
    nan = shapes.copy()
    nan[2, 7, 1] = np.nan
    good = mesh_bytes(shapes[0], faces)
    nonmanifold = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4], [2, 3, 4]])
    fan = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    obj = npz_bytes(vertices=np.array([{"a": 1}], dtype=object), faces=faces)
    return {
        "garbage bytes": (
            [("files", ("junk.ply", b"this is not a mesh\x00\x01", "x/y"))],
            "junk.ply",
        ),
        "truncated ply": ([("files", ("cut.ply", good[: len(good) // 2], "x/y"))], "cut.ply"),
        "unknown format": ([("files", ("tube.xyz", good, "x/y"))], "unknown mesh format"),
        "vertex count differs": (
            [
                ("files", ("a.ply", good, "x/y")),
                ("files", ("b.ply", mesh_bytes(other[0], other_faces), "x/y")),
            ],
            "b.ply",
        ),
        "connectivity differs": (
            [
                ("files", ("a.ply", good, "x/y")),
                ("files", ("c.ply", mesh_bytes(shapes[1], permuted), "x/y")),
            ],
            "c.ply",
        ),
        "NaN coordinates": (
            [("files", ("nan.npz", npz_bytes(vertices=nan, faces=faces), "x/y"))],
            "nan",
        ),
        "non-manifold": (
            [("files", ("fan.obj", mesh_bytes(fan, nonmanifold, "obj"), "x/y"))],
            "fan.obj",
        ),
        "npz without faces": (
            [("files", ("v.npz", npz_bytes(vertices=shapes), "x/y"))],
            "'faces'",
        ),
        "npz of objects": ([("files", ("o.npz", obj, "x/y"))], "o.npz"),
        "npz not a zip": ([("files", ("z.npz", b"PK-not-really", "x/y"))], "z.npz"),
        "npz with others": (
            [
                ("files", ("d.npz", npz_bytes(vertices=shapes, faces=faces), "x/y")),
                ("files", ("a.ply", good, "x/y")),
            ],
            "only file",
        ),
        "faces out of range": (
            [("files", ("r.npz", npz_bytes(vertices=shapes, faces=faces + 1000), "x/y"))],
            "r.npz",
        ),
    }


@pytest.mark.parametrize("case", list(_bad_uploads()))
def test_bad_uploads_are_422_naming_the_problem(client, case):
    files, word = _bad_uploads()[case]
    before = len(client.get("/v1/datasets").json()["datasets"])
    r = client.post("/v1/datasets", files=files)
    assert_problem(r, 422, word)
    assert len(client.get("/v1/datasets").json()["datasets"]) == before  # nothing stored
    assert client.get("/healthz").status_code == 200


def test_missing_files_field(client):
    r = client.post("/v1/datasets", data={"name": "nothing"})
    assert_problem(r, 422, "files", code="validation_error")
    r = client.post("/v1/datasets", files=tube_files()[:2], data={"name": "../../etc"})
    assert_problem(r, 422, "name")


def test_oversized_upload_is_413(client):
    big = b"ply\n" + b"0" * (UPLOAD_LIMIT + 100_000)
    r = client.post("/v1/datasets", files={"files": ("big.ply", big)})
    assert_problem(r, 413, str(UPLOAD_LIMIT), code="payload_too_large")

    def chunks():  # no Content-Length: counted as it arrives
        boundary = b"--xyz\r\n"
        yield boundary + b'Content-Disposition: form-data; name="files"; filename="big.ply"\r\n\r\n'
        for _ in range(30):
            yield b"0" * 100_000
        yield b"\r\n--xyz--\r\n"

    r = client.post(
        "/v1/datasets",
        content=chunks(),
        headers={"Content-Type": "multipart/form-data; boundary=xyz"},
    )
    assert_problem(r, 413, str(UPLOAD_LIMIT))
    # an .npz small on the wire that would expand far beyond the limit
    zeros = io.BytesIO()
    np.savez_compressed(zeros, vertices=np.zeros((1, 1_000_000, 3)), faces=np.zeros((1, 3), int))
    assert len(zeros.getvalue()) < UPLOAD_LIMIT
    r = client.post("/v1/datasets", files={"files": ("bomb.npz", zeros.getvalue())})
    assert_problem(r, 413, "expands")
    assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize(
    "ref, status",
    [
        ("0" * 32, 404),
        ("abc", 404),  # a name no dataset has
        ("ABCDEF0123456789ABCDEF0123456789", 404),  # not an id (upper case), so a name
        ("%2e%2e", 422),
        ("..%2F..%2Fetc%2Fpasswd", 404),
        ("..%5C..%5Cwindows", 422),
        ("0" * 31 + "g", 404),
        ("-x", 422),  # a name starts with a letter or digit
        ("a" * 65, 422),
    ],
)
def test_unknown_and_malformed_dataset_ids(client, ref, status):
    for method, path in (("GET", f"/v1/datasets/{ref}"), ("DELETE", f"/v1/datasets/{ref}")):
        r = client.request(method, path)
        assert r.status_code == status, (method, path, r.text)
        assert r.json()["detail"]
    r = client.get(f"/v1/datasets/{ref}/meshes/0")
    assert r.status_code in (404, 422)


def test_dataset_by_name(client):
    """A dataset's unique name stands for its id (as a model's does): metadata, meshes, builds
    (the request's dataset_id), delete; a name two datasets share is a 409 naming the count."""
    shapes, faces = tube_shapes()
    r = client.post("/v1/datasets", files=tube_files()[:3], data={"name": "named-once"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert client.get("/v1/datasets/named-once").json() == body
    r = client.get("/v1/datasets/named-once/meshes/2?format=json")
    assert r.status_code == 200, r.text
    np.testing.assert_array_equal(np.asarray(r.json()["vertices"]), shapes[2])
    # POST /v1/models resolves the name before its checks: J > n - 1 is the complaint, not the id
    r = client.post("/v1/models", json={"dataset_id": "named-once", "K": 2, "J": 5})
    assert_problem(r, 422, "J must be")
    assert_problem(client.post("/v1/models", json={"dataset_id": "named-never"}), 404, "named")
    for _ in range(2):
        r = client.post("/v1/datasets", files=tube_files()[:2], data={"name": "named-twice"})
        assert r.status_code == 201, r.text
    assert_problem(client.get("/v1/datasets/named-twice/meshes/0"), 409, "2 datasets")
    assert_problem(client.delete("/v1/datasets/named-twice"), 409, "use the id")
    assert client.delete("/v1/datasets/named-once").status_code == 204
    assert_problem(client.get(f"/v1/datasets/{body['id']}"), 404, body["id"])
    for d in client.get("/v1/datasets").json()["datasets"]:
        if d["name"] == "named-twice":
            assert client.delete(f"/v1/datasets/{d['id']}").status_code == 204


def test_dataset_mesh_index_and_format(client, dataset):
    assert_problem(client.get(f"/v1/datasets/{dataset['id']}/meshes/5"), 404, "0..4")
    assert_problem(client.get(f"/v1/datasets/{dataset['id']}/meshes/x"), 422, "index")
    assert_problem(client.get(f"/v1/datasets/{dataset['id']}/meshes/0?format=xyz"), 422, "format")
