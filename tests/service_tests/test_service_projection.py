"""Projection, reconstruction and editing against a real server: the results are core's, and
bad input (wrong vertex count, other connectivity, NaN, malformed files and bodies, bad alpha or
rho, bad handles, unknown models) gets the right 4xx with a message while the server keeps
serving."""

from __future__ import annotations

import json

import numpy as np

from .helpers import assert_problem, mesh_bytes, tube_shapes

HELD_OUT_TUBE = (0.8, 0.1)


def test_projection_is_cores(client, built, model):
    from shellpga.core import edit, project, reconstruct

    mid = built["model_id"]
    shapes, faces = tube_shapes((HELD_OUT_TUBE,))
    x = shapes[0]
    alone = project(model, x)
    for fmt in ("obj", "off"):
        r = client.post(
            f"/v1/models/{mid}/project", files={"file": (f"s.{fmt}", mesh_bytes(x, faces, fmt))}
        )
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["alpha"], alone.alpha, atol=1e-6)
    r = client.post(f"/v1/models/{mid}/project", json={"vertices": x.tolist(), "return_mesh": True})
    body = r.json()
    np.testing.assert_allclose(body["vertices"], alone.aligned_mesh, atol=1e-6)
    assert abs(body["residual"] - alone.residual) < 1e-8 * max(1.0, alone.residual)

    # the vertex metric: core's result, its vertex distances; a metric it does not know is 422
    from shellpga.core import ProjectionOptions

    vertex = project(model, x, ProjectionOptions(metric="vertex"))
    r = client.post(f"/v1/models/{mid}/project?metric=vertex", json={"vertices": x.tolist()})
    assert r.status_code == 200, r.text
    v = r.json()
    assert v["metric"] == "vertex" and body["metric"] == "energy"
    np.testing.assert_allclose(v["alpha"], vertex.alpha, atol=1e-6)
    assert v["vertex_distance"] < v["mean_vertex_distance"] and body["vertex_distance"] is None
    r = client.post(f"/v1/models/{mid}/project?metric=l2", json={"vertices": x.tolist()})
    assert_problem(r, 422, "metric")

    r = client.post(
        f"/v1/models/{mid}/reconstruct?format=json&level=coarse",
        json={"alpha": body["alpha"], "rho": body["rho"], "level": "coarse"},
    )
    assert r.status_code == 200, r.text
    coarse = reconstruct(model, np.asarray(body["alpha"]), body["rho"], level="coarse")
    np.testing.assert_allclose(r.json()["vertices"], coarse, atol=1e-8)
    assert len(r.json()["faces"]) == len(model.coarse_faces)

    ids = [0, 20, 50, 90, 130, 170, 191]
    r = client.post(
        f"/v1/models/{mid}/edit",
        json={"handle_ids": ids, "handle_positions": x[ids].tolist(), "level": "full"},
    )
    assert r.status_code == 200, r.text
    mine = edit(model, ids, x[ids])
    np.testing.assert_allclose(r.json()["alpha"], mine.projection.alpha, atol=1e-6)
    np.testing.assert_allclose(r.json()["vertices"], mine.shape, atol=1e-6)


def test_projection_bad_input(client, built):
    mid = built["model_id"]
    shapes, faces = tube_shapes((HELD_OUT_TUBE,))
    x = shapes[0]
    url = f"/v1/models/{mid}/project"

    # wrong vertex count, as JSON and as a file of another grid
    assert_problem(client.post(url, json={"vertices": x[:-1].tolist()}), 422, "191 vertices", "192")
    other, other_faces = tube_shapes((HELD_OUT_TUBE,), grid=(10, 16))
    r = client.post(url, files={"file": ("o.ply", mesh_bytes(other[0], other_faces))})
    assert_problem(r, 422, "o.ply", "vertices")
    # same vertex count, other connectivity (faces reversed in order)
    r = client.post(url, files={"file": ("p.ply", mesh_bytes(x, faces[::-1]))})
    assert_problem(r, 422, "p.ply", "connectivity")
    # NaN / inf coordinates
    bad = x.tolist()
    bad[3][1] = float("nan")
    r = client.post(
        url, content=json.dumps({"vertices": bad}), headers={"content-type": "application/json"}
    )
    assert_problem(r, 422, "nan")
    bad[3][1] = float("inf")
    r = client.post(
        url, content=json.dumps({"vertices": bad}), headers={"content-type": "application/json"}
    )
    assert_problem(r, 422)
    # malformed bodies and files
    assert_problem(client.post(url, json={"vertices": [[1, 2]] * 192}), 422, "[x, y, z]")
    assert_problem(client.post(url, json={"verts": x.tolist()}), 422, "verts")
    r = client.post(url, content=b"{nope", headers={"content-type": "application/json"})
    assert_problem(r, 422, "json")
    assert_problem(client.post(url, files={"file": ("a.ply", b"ply\ngarbage")}), 422, "a.ply")
    assert_problem(client.post(url, files={"other": ("a.ply", b"x")}), 422, "'file'")
    r = client.post(url, content=b"abc", headers={"content-type": "text/plain"})
    assert_problem(r, 400, "content type")
    # unknown and malformed model ids
    assert_problem(
        client.post(f"/v1/models/{'e' * 64}/project", json={"vertices": x.tolist()}),
        404,
        "no model",
    )
    assert_problem(
        client.post("/v1/models/no-such-model/project", json={"vertices": x.tolist()}),
        404,
        "no-such-model",
    )
    assert_problem(
        client.post("/v1/models/bad!name/project", json={"vertices": x.tolist()}),
        422,
        "invalid model id",
    )

    # reconstruct: bad alpha and rho
    rec = f"/v1/models/{mid}/reconstruct"
    assert_problem(client.post(rec, json={"alpha": [0.1], "rho": 1}), 422, "alpha", "2j = 4")
    assert_problem(client.post(rec, json={"alpha": [0.9, 0.9, 0, 0], "rho": 1}), 422, "sum")
    assert_problem(client.post(rec, json={"alpha": [-0.5, 0, 0, 0], "rho": 1}), 422, ">= 0")
    assert_problem(client.post(rec, json={"alpha": [0, 0, 0, 0], "rho": 0}), 422, "rho")
    assert_problem(client.post(rec, json={"alpha": [0, 0, 0, 0], "rho": 2}), 422, "rho")
    assert_problem(
        client.post(rec, json={"alpha": [0, 0, 0, 0], "rho": 1, "level": "x"}), 422, "level"
    )
    r = client.post(rec, json={"alpha": [0, 0, 0, 0], "rho": 1}, headers={"Accept": "image/png"})
    assert_problem(r, 406, "image/png")

    # edit: bad handles
    ed = f"/v1/models/{mid}/edit"
    r = client.post(ed, json={"handle_ids": [0, 1, 500], "handle_positions": x[[0, 1, 2]].tolist()})
    assert_problem(r, 422, "500")
    r = client.post(ed, json={"handle_ids": [0, 1, 2], "handle_positions": x[[0, 1]].tolist()})
    assert_problem(r, 422, "handle")
    r = client.post(ed, json={"handle_ids": [0, 1, 2], "handle_positions": [[0, 0]] * 3})
    assert_problem(r, 422, "[x, y, z]")
    pos = x[[0, 1, 2]].tolist()
    pos[1][0] = float("nan")
    r = client.post(
        ed,
        content=json.dumps({"handle_ids": [0, 1, 2], "handle_positions": pos}),
        headers={"content-type": "application/json"},
    )
    assert_problem(r, 422)

    # still serving
    assert client.post(url, json={"vertices": x.tolist()}).status_code == 200
