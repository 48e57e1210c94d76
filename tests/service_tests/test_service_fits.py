"""Fit sessions against a real server: the full path (dataset, build job, projection,
reconstruction, editing, a 50-frame WebSocket stream in JSON and binary frames, the sequence as
JSON and .npz, a frame as a mesh), a SIGKILL mid-stream and a restart, concurrent streams and
projections while a build runs, a recorded file as a job, bad input and API keys."""

from __future__ import annotations

import io
import json
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from .helpers import (
    BUILD,
    GRID,
    TUBES,
    assert_problem,
    mesh_bytes,
    tube_files,
    tube_shapes,
    wait_job,
)

#: A pose the model has not seen (tests/conftest.py's HELD_OUT_TUBE).
HELD_OUT_TUBE = (0.8, 0.1)
L = 12


def layout_ids(seed=0, L=L):
    return np.random.default_rng(seed).choice(GRID[0] * GRID[1], L, replace=False).tolist()


def motion(n, ids, seed=0):
    """n marker frames (n, L, 3): a tube bending and twisting while it turns and moves."""
    from shellpga.core import tube_vertices

    frames = []
    phase = np.random.default_rng(seed).uniform(0, 1)
    for k in range(n):
        t = k / max(n - 1, 1)
        x = tube_vertices(*GRID, bend=0.3 + 0.8 * t, twist=0.3 * np.sin(2 * np.pi * (t + phase)))
        a = 0.4 * t
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        frames.append((x @ R.T + [0.2 * t, -0.1 * t, 0.05])[ids])
    return np.stack(frames)


def ws_url(server, session_id, token=None):
    url = server.url.replace("http://", "ws://") + f"/v1/fits/{session_id}/stream"
    return url + (f"?token={token}" if token else "")


def stream(server, session_id, frames, binary=(), token=None, f32=()):
    """Send every frame over one WebSocket (frame i binary when i in `binary`), one reply each."""
    replies = []
    with connect(ws_url(server, session_id, token), max_size=None, open_timeout=30) as ws:
        for i, x in enumerate(frames):
            if i in f32:
                ws.send(np.ascontiguousarray(x, dtype="<f4").tobytes())
            elif i in binary:
                ws.send(np.ascontiguousarray(x, dtype="<f8").tobytes())
            else:
                ws.send(json.dumps({"markers": np.asarray(x).tolist()}))
            replies.append(json.loads(ws.recv(timeout=60)))
    return replies


def new_session(client, model_id, ids=None, **extra):
    body = {"model_id": model_id, "layout": {"vertex_ids": ids or layout_ids()}, "gamma": 1.0}
    r = client.post("/v1/fits", json={**body, **extra})
    assert r.status_code == 201, r.text
    return r.json()


def fit_local(fitter, x):
    """core's Fitter with the server's retry policy (`FitSessions._fit_one`)."""
    from shellpga.service.fitting_sessions import FitSessions

    return FitSessions._fit_one(fitter, x, False)


def load_ply(data: bytes):
    from shellpga.core import load_mesh

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.ply"
        p.write_bytes(data)
        mesh = load_mesh(p)
    return mesh.vertices, mesh.faces


def test_full_path(server, client, dataset, built, model):
    # the dataset and the build job, watched by polling and Server-Sent Events (conftest)
    assert dataset["n"] == len(TUBES)
    progress = [p["progress"] for p in built["polls"]]
    assert progress == sorted(progress) and built["job"]["state"] == "succeeded"
    assert any(e == "progress" or d.get("state") == "running" for e, d in built["events"])
    mid = built["model_id"]
    shapes, faces = tube_shapes((HELD_OUT_TUBE,))
    held_out = shapes[0]

    # projection of a held-out tube: multipart file and JSON agree
    r = client.post(
        f"/v1/models/{mid}/project?return_mesh=true",
        files={"file": ("held_out.ply", mesh_bytes(held_out, faces))},
    )
    assert r.status_code == 200, r.text
    proj = r.json()
    assert set(proj) >= {"alpha", "rho", "residual", "mean_residual", "fell_back_to_mean"}
    assert len(proj["alpha"]) == 2 * model.J and 0 < proj["rho"] <= 1
    assert proj["residual"] < proj["mean_residual"] and not proj["fell_back_to_mean"]
    r = client.post(f"/v1/models/{mid}/project", json={"vertices": held_out.tolist()})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["alpha"], proj["alpha"], atol=1e-7)
    assert r.json()["vertices"] is None

    # reconstruction from (alpha, rho): the projected mesh, up to its rigid motion
    body = {"alpha": proj["alpha"], "rho": proj["rho"]}
    r = client.post(f"/v1/models/{mid}/reconstruct?format=ply", json=body)
    assert r.status_code == 200 and r.headers["content-type"] == "application/ply", r.text
    rec, rec_faces = load_ply(r.content)
    np.testing.assert_array_equal(rec_faces, faces)
    T = np.asarray(proj["rigid"])
    np.testing.assert_allclose(rec @ T[:3, :3].T + T[:3, 3], proj["vertices"], atol=1e-6)
    r = client.post(
        f"/v1/models/{mid}/reconstruct", json=body, headers={"Accept": "application/json"}
    )
    assert r.status_code == 200 and len(r.json()["vertices"]) == len(held_out)

    # editing with 10 handles: met exactly
    ids = layout_ids(seed=3, L=10)
    r = client.post(
        f"/v1/models/{mid}/edit",
        json={"handle_ids": ids, "handle_positions": held_out[ids].tolist()},
    )
    assert r.status_code == 200, r.text
    e = r.json()
    np.testing.assert_allclose(np.asarray(e["vertices"])[ids], held_out[ids], atol=1e-9)
    assert len(e["alpha"]) == 2 * model.J and len(e["projection"]["vertices"]) == len(held_out)

    # a fit session, 50 frames over a WebSocket: JSON, float64 and float32 binary frames
    ids = layout_ids()
    session = new_session(client, mid, ids)
    assert session["markers"] == L and session["frames"] == 0
    frames = motion(50, ids)
    t0 = time.perf_counter()
    replies = stream(server, session["id"], frames, binary=set(range(1, 50, 2)), f32={48})
    ws_seconds = time.perf_counter() - t0
    assert [r.get("frame") for r in replies] == list(range(50)), [
        (i, r) for i, r in enumerate(replies) if "error" in r
    ]
    for r in replies:
        assert set(r) >= {"frame", "alpha", "rho", "marker_rms"} and len(r["alpha"]) == 4
    size = float(np.linalg.norm(np.ptp(model.mean, axis=0)))
    assert max(r["marker_rms"] for r in replies) < 0.05 * size
    server_seconds = sum(r["seconds"] for r in replies)
    print(f"\n50 frames over WS: {ws_seconds:.2f} s wall, {server_seconds:.2f} s fitting")

    info = client.get(f"/v1/fits/{session['id']}").json()
    assert info["frames"] == 50 and info["model_id"] == mid

    # the sequence: JSON and npz agree with the replies
    seq = client.get(f"/v1/fits/{session['id']}/sequence").json()
    assert seq["model_id"] == mid and len(seq["frames"]) == 50
    for got, sent in zip(seq["frames"], replies, strict=True):
        assert got["frame"] == sent["frame"] and got["alpha"] == sent["alpha"]
        assert got["rho"] == sent["rho"] and got["marker_rms"] == sent["marker_rms"]
    r = client.get(f"/v1/fits/{session['id']}/sequence?format=npz")
    assert r.status_code == 200, r.text
    from shellpga.core import load_sequence

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "s.npz"
        p.write_bytes(r.content)
        npz = load_sequence(p)
    assert npz.frames == 50 and npz.model_id == mid
    np.testing.assert_array_equal(npz.alpha, [f["alpha"] for f in seq["frames"]])

    # a frame as a mesh, placed on its markers
    for k in (0, 31, 49):
        r = client.get(f"/v1/fits/{session['id']}/frames/{k}/mesh?format=ply")
        assert r.status_code == 200, r.text
        mesh, mesh_faces = load_ply(r.content)
        np.testing.assert_array_equal(mesh_faces, faces)
        rms = float(np.sqrt(np.mean(np.sum((mesh[ids] - frames[k]) ** 2, axis=1))))
        assert rms <= 1.5 * replies[k]["marker_rms"] + 1e-9, (k, rms, replies[k]["marker_rms"])

    # the batch route continues the same sequence
    r = client.post(f"/v1/fits/{session['id']}/frames", json={"frames": frames[:2].tolist()})
    assert r.status_code == 200, r.text
    assert [f["frame"] for f in r.json()["frames"]] == [50, 51]

    metrics = client.get("/metrics").text
    assert 'shellpga_frames_fitted_total{transport="websocket"} 50.0' in metrics
    assert client.delete(f"/v1/fits/{session['id']}").status_code == 204
    assert_problem(client.get(f"/v1/fits/{session['id']}"), 404, "no fit session")


def test_in_process_matches_and_ws_overhead(server, client, built, model):
    """The server's fits are core's; the per-frame WebSocket overhead, measured."""
    from shellpga.core import FitOptions, Fitter, MarkerLayout

    ids = layout_ids(seed=5)
    frames = motion(4, ids, seed=5)
    fitter = Fitter(model, MarkerLayout.from_vertex_ids(ids), FitOptions(gamma=1.0))
    t0 = time.perf_counter()
    local = [fit_local(fitter, x) for x in frames]
    local_s = time.perf_counter() - t0
    session = new_session(client, built["model_id"], ids)
    t0 = time.perf_counter()
    replies = stream(server, session["id"], frames, binary=set(range(4)))
    ws_s = time.perf_counter() - t0
    for f, r in zip(local, replies, strict=True):
        assert "error" not in r, r
        np.testing.assert_allclose(r["alpha"], f.alpha, atol=2e-3)
        assert abs(r["marker_rms"] - f.marker_rms) < 0.05 * f.marker_rms + 1e-6
    print(f"\nper frame: in-process {local_s / 4 * 1e3:.0f} ms, over WS {ws_s / 4 * 1e3:.0f} ms")
    client.delete(f"/v1/fits/{session['id']}")


def test_a_tracking_session_is_cores_stream_fitter(server, client, built, model):
    """tracking_radius: the session answers on core's StreamFitter. Up to the first frame
    beyond the radius its answers are core's (the same frames tracked, the same alpha); once
    final, every provisional frame is replaced by its exact fit, which is core's exact fit of
    that frame; the info and the sequence name the radius."""
    from shellpga.core import (
        FitOptions,
        Fitter,
        MarkerLayout,
        StreamFitter,
        align_rigidly,
        load_sequence,
        reconstruct,
    )

    ids = layout_ids(seed=7)
    layout = MarkerLayout.from_vertex_ids(ids)
    frames = motion(12, ids, seed=7)[:6]  # a few frames within the radius, then beyond
    options = FitOptions(gamma=1.0, tracking=True, tracking_radius=0.01)
    local_stream = StreamFitter(model, layout, options)
    local = [local_stream.answer(x) for x in frames]
    local_stream.close()
    far = next(k for k, f in enumerate(local) if f.provisional)
    assert far >= 2 and not local[0].tracked and all(f.tracked for f in local[1:])
    session = new_session(client, built["model_id"], ids, tracking_radius=0.01)
    assert session["tracking_radius"] == 0.01 and session["final"]
    replies = stream(server, session["id"], frames, binary={1, 2})
    assert [r["tracked"] for r in replies] == [f.tracked for f in local]
    for f, r in list(zip(local, replies, strict=True))[: far + 1]:
        assert (r["rounds"] == 0) == r["tracked"] and r["provisional"] == f.provisional
        np.testing.assert_allclose(r["alpha"], f.alpha, atol=1e-6)
        assert abs(r["marker_rms"] - f.marker_rms) < 1e-6 * f.marker_rms + 1e-9
    provisional = [r["frame"] for r in replies if r["provisional"]]
    deadline = time.monotonic() + 600
    while not (info := client.get(f"/v1/fits/{session['id']}").json())["final"]:
        assert info["provisional_frames"] >= 1 and time.monotonic() < deadline, info
        time.sleep(0.2)
    assert info["provisional_frames"] == 0 and info["refitting"] == 0
    seq = client.get(f"/v1/fits/{session['id']}/sequence").json()["frames"]
    for k in provisional:
        got = seq[k]
        assert not got["provisional"] and not got["tracked"] and not got["fallback"], got
        cold = fit_local(Fitter(model, layout, FitOptions(gamma=1.0)), frames[k])
        # the same shape; its name (alpha, rho) may differ: a tracking reference keeps room
        shape = reconstruct(model, got["alpha"], got["rho"], level="full")
        target = reconstruct(model, cold.alpha, cold.rho, level="full")
        miss = align_rigidly(shape, target, model.faces) - target
        assert np.sqrt(np.mean(np.sum(miss**2, 1))) < 1e-3 * np.linalg.norm(np.ptp(target, 0))
        assert abs(got["marker_rms"] - cold.marker_rms) < 0.05 * cold.marker_rms + 1e-6
    r = client.get(f"/v1/fits/{session['id']}/sequence?format=npz")
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "s.npz").write_bytes(r.content)
        stored = load_sequence(Path(d) / "s.npz")
    assert stored.options["tracking_radius"] == 0.01
    assert stored.tracked == [r["tracked"] and r["frame"] not in provisional for r in replies]
    metrics = client.get("/metrics").text
    assert "shellpga_frames_refined_total" in metrics
    client.delete(f"/v1/fits/{session['id']}")


def test_restart_mid_stream(make_server, model_file):
    srv = make_server("fitrestart")
    up = srv.client.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)})
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    ids = layout_ids(seed=1)
    session = new_session(srv.client, mid, ids)
    sid = session["id"]
    frames = motion(6, ids, seed=1)

    received = []
    ws = connect(ws_url(srv, sid), open_timeout=30)
    for x in frames[:3]:
        ws.send(json.dumps({"markers": x.tolist()}))
        received.append(json.loads(ws.recv(timeout=60)))
    ws.send(json.dumps({"markers": frames[3].tolist()}))  # in flight when the server dies
    srv.kill()
    ws.close()

    srv.start()
    c = srv.client
    seq = c.get(f"/v1/fits/{sid}/sequence").json()
    assert len(seq["frames"]) in (3, 4)  # frame 3 may have been stored before the kill
    for got, sent in zip(seq["frames"], received, strict=False):
        assert got["alpha"] == sent["alpha"] and got["rho"] == sent["rho"]
    n = len(seq["frames"])
    more = stream(srv, sid, frames[n:], binary={0})  # continues, cold-started
    assert [r["frame"] for r in more] == list(range(n, 6))
    assert c.get(f"/v1/fits/{sid}").json()["frames"] == 6
    assert len(c.get(f"/v1/fits/{sid}/sequence").json()["frames"]) == 6


def test_concurrent_streams_and_projections_during_a_build(server, client, built, model):
    from shellpga.core import FitOptions, Fitter, MarkerLayout, project

    mid = built["model_id"]
    # the session model's tubes and sizes: the build compiles nothing new, the test's time is
    # the concurrency it checks
    ds = client.post("/v1/datasets", files=tube_files(), data={"name": "busy"}).json()
    job = client.post("/v1/models", json={"dataset_id": ds["id"], **BUILD}).json()["job_id"]
    wait_job(client, job, states={"running"}, timeout=60)

    plans = [
        (layout_ids(seed=10 + i), motion(5, layout_ids(seed=10 + i), seed=i)) for i in range(2)
    ]
    sessions = [new_session(client, mid, ids)["id"] for ids, _ in plans]
    shapes, faces = tube_shapes(((0.8, 0.1), (0.2, 0.5), (1.2, -0.1)))
    results: dict = {}
    errors: list = []

    def run_stream(i):
        try:
            results[("stream", i)] = stream(server, sessions[i], plans[i][1], binary={1, 3})
        except Exception as exc:
            errors.append(exc)

    def run_projection(i):
        try:
            with httpx.Client(base_url=server.url, timeout=120) as c:
                r = c.post(f"/v1/models/{mid}/project", json={"vertices": shapes[i].tolist()})
                assert r.status_code == 200, r.text
                results[("project", i)] = r.json()
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run_stream, args=(i,)) for i in range(2)]
    threads += [threading.Thread(target=run_projection, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    # the server keeps answering meanwhile
    for _ in range(3):
        assert client.get("/healthz").status_code == 200
        assert client.get(f"/v1/jobs/{job}").json()["state"] in ("running", "succeeded")
        time.sleep(0.3)
    for t in threads:
        t.join(180)
    assert not errors, errors
    assert client.get(f"/v1/jobs/{job}").json()["state"] in ("running", "succeeded")

    for i in range(3):  # each projection is the one core computes alone
        alone = project(model, shapes[i])
        np.testing.assert_allclose(results[("project", i)]["alpha"], alone.alpha, atol=1e-6)
    for i, (ids, frames) in enumerate(plans):
        replies = results[("stream", i)]
        assert [r.get("frame") for r in replies] == list(range(5)), replies
        fitter = Fitter(model, MarkerLayout.from_vertex_ids(ids), FitOptions(gamma=1.0))
        for x, r in zip(frames, replies, strict=True):
            np.testing.assert_allclose(r["alpha"], fit_local(fitter, x).alpha, atol=2e-3)
    assert wait_job(client, job, timeout=180)["state"] == "succeeded"
    for sid in sessions:
        client.delete(f"/v1/fits/{sid}")


def test_recording_as_a_job(client, built):
    ids = layout_ids(seed=2)
    names = [f"m{i}" for i in range(L)]
    session = new_session(client, built["model_id"], ids)
    frames = motion(4, ids, seed=2)
    frames[2, 3] = np.nan  # a gap: left out of its frame
    buf = io.BytesIO()
    np.save(buf, frames)
    r = client.post(
        f"/v1/fits/{session['id']}/recording", files={"file": ("take.npy", buf.getvalue())}
    )
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["job_id"], timeout=120)
    assert job["state"] == "succeeded" and job["kind"] == "fit_file", job
    assert job["result"]["frames"] == 4 and job["result"]["first_frame"] == 0
    assert client.get(f"/v1/fits/{session['id']}").json()["frames"] == 4

    # a CSV with labels, matched to a named layout by name (file columns in another order)
    named = new_session(client, built["model_id"], None, layout={"vertex_ids": ids, "names": names})
    order = list(reversed(range(L)))
    header = ",".join(f"{names[j]}_{a}" for j in order for a in "xyz")
    rows = [",".join(format(float(v), ".17g") for j in order for v in f[j]) for f in motion(2, ids)]
    csv = (header + "\n" + "\n".join(rows) + "\n").encode()
    r = client.post(f"/v1/fits/{named['id']}/recording", files={"file": ("take.csv", csv)})
    assert r.status_code == 202, r.text
    assert wait_job(client, r.json()["job_id"], timeout=120)["state"] == "succeeded"

    # bad recordings: refused at once
    bad = io.BytesIO()
    np.save(bad, frames[:, :5])
    r = client.post(
        f"/v1/fits/{session['id']}/recording", files={"file": ("x.npy", bad.getvalue())}
    )
    assert_problem(r, 422, "5 markers", str(L))
    r = client.post(f"/v1/fits/{session['id']}/recording", files={"file": ("x.txt", b"1,2,3")})
    assert_problem(r, 422, "unknown recording format")
    r = client.post(f"/v1/fits/{session['id']}/recording", files={"file": ("x.c3d", b"junk")})
    assert_problem(r, 422, "x.c3d")
    for sid in (session["id"], named["id"]):
        client.delete(f"/v1/fits/{sid}")


def test_bad_input(server, client, built):
    mid = built["model_id"]
    M = GRID[0] * GRID[1]
    base = {"model_id": mid, "layout": {"vertex_ids": layout_ids()}}
    # session creation
    assert_problem(client.post("/v1/fits", json={**base, "gamma": 0}), 422, "gamma")
    assert_problem(client.post("/v1/fits", json={**base, "gamma": -1}), 422, "gamma")
    r = client.post("/v1/fits", json={**base, "level": "fine"})
    assert_problem(r, 422, "level")
    r = client.post("/v1/fits", json={**base, "tracking_radius": 0})
    assert_problem(r, 422, "tracking_radius")
    r = client.post("/v1/fits", json={**base, "tracking_radius": 0.01, "level": "full"})
    assert_problem(r, 422, "tracking", "coarse")
    r = client.post("/v1/fits", json={**base, "layout": {"vertex_ids": [0, 1, M]}})
    assert_problem(r, 422, f"vertex id {M}", "out of range", code="marker_error")
    r = client.post("/v1/fits", json={**base, "layout": {"vertex_ids": [0, 1, 1]}})
    assert_problem(r, 422, "duplicates")
    r = client.post(
        "/v1/fits",
        json={**base, "layout": {"face_ids": [0, 1, 10**6], "barycentric": [[1, 0, 0]] * 3}},
    )
    assert_problem(r, 422, "face id", "out of range")
    r = client.post("/v1/fits", json={**base, "layout": {"face_ids": [0, 1, 2]}})
    assert_problem(r, 422, "barycentric")
    r = client.post("/v1/fits", json={**base, "layout": {"vertex_ids": [0, 1, 2], "bogus": 1}})
    assert_problem(r, 422, "layout.bogus")
    r = client.post("/v1/fits", json={**base, "model_id": "f" * 64})
    assert_problem(r, 404, "no model")
    r = client.post("/v1/fits", json={**base, "model_id": "../etc"})
    assert_problem(r, 422, "invalid model id")

    # frames of a session
    session = new_session(client, mid)
    sid = session["id"]
    good = motion(1, layout_ids())[0]
    r = client.post(f"/v1/fits/{sid}/frames", json={"frames": [good[:5].tolist()]})
    assert_problem(r, 422, f"{L} markers", "got 5")
    nan = good.copy()
    nan[2, 1] = np.nan
    text = json.dumps({"frames": [good.tolist(), nan.tolist()]})  # NaN as JSON extension
    r = client.post(
        f"/v1/fits/{sid}/frames", content=text, headers={"content-type": "application/json"}
    )
    assert_problem(r, 422, "frame 1", "nan")
    inf = good.copy()
    inf[0, 0] = np.inf
    text = json.dumps({"frames": [inf.tolist()]})
    r = client.post(
        f"/v1/fits/{sid}/frames", content=text, headers={"content-type": "application/json"}
    )
    assert_problem(r, 422, "inf")
    r = client.post(f"/v1/fits/{sid}/frames", json={"frames": [[[1, 2]] * L]})
    assert_problem(r, 422, "[x, y, z]")
    assert_problem(client.post(f"/v1/fits/{sid}/frames", json={"frames": []}), 422, "empty")
    assert client.get(f"/v1/fits/{sid}").json()["frames"] == 0  # nothing was fitted

    # unknown and malformed ids
    unknown = "0" * 32
    for path in (
        f"/v1/fits/{unknown}",
        f"/v1/fits/{unknown}/sequence",
        f"/v1/fits/{unknown}/frames/0/mesh",
    ):
        assert_problem(client.get(path), 404, "no fit session")
    assert_problem(client.delete(f"/v1/fits/{unknown}"), 404, "no fit session")
    r = client.post(f"/v1/fits/{unknown}/frames", json={"frames": [good.tolist()]})
    assert_problem(r, 404, "no fit session")
    assert_problem(client.get("/v1/fits/not-an-id"), 422, "invalid fit session id")
    assert_problem(client.get(f"/v1/fits/{sid}/frames/0/mesh"), 404, "no frame 0")
    assert_problem(client.get(f"/v1/fits/{sid}/sequence?format=zip"), 422, "format")

    # the stream: bad frames get an error reply, the stream stays open
    with connect(ws_url(server, sid), open_timeout=30) as ws:
        bad = [
            json.dumps({"markers": good[:3].tolist()}),
            json.dumps({"markers": nan.tolist()}).replace("NaN", "NaN"),
            np.zeros(7).tobytes(),
            "not json",
            json.dumps([1, 2, 3]),
            json.dumps({"markers": [["a", "b", "c"]] * L}),
        ]
        words = [
            f"{L} markers",
            "nan",
            "binary frame of 56 bytes",
            "invalid json",
            "markers",
            "numbers",
        ]
        for message, word in zip(bad, words, strict=True):
            ws.send(message)
            reply = json.loads(ws.recv(timeout=30))
            assert "error" in reply and word in reply["error"].lower(), (word, reply)
        ws.send(good.astype("<f8").tobytes())
        reply = json.loads(ws.recv(timeout=60))
        assert reply["frame"] == 0, reply
    # an unknown session: an error message, then the close
    with connect(ws_url(server, unknown), open_timeout=30) as ws:
        reply = json.loads(ws.recv(timeout=30))
        assert "no fit session" in reply["error"]
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=30)
        assert ws.close_code == 4404
    assert client.get("/healthz").status_code == 200
    client.delete(f"/v1/fits/{sid}")


def test_api_keys(make_server, model_file):
    keys = {"reader-key-1": ["read"], "fitter-key-1": ["fit"], "admin-key-01": ["admin"]}
    srv = make_server("fitkeys", SHELLPGA_API_KEYS=json.dumps(keys))
    c = srv.client
    admin = {"Authorization": "Bearer admin-key-01"}
    fit = {"Authorization": "Bearer fitter-key-1"}
    read = {"Authorization": "Bearer reader-key-1"}
    up = c.post("/v1/models/upload", files={"file": ("t.spga", model_file)}, headers=admin)
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    body = {"model_id": mid, "layout": {"vertex_ids": layout_ids()}}
    assert_problem(c.post("/v1/fits", json=body), 401, "missing api key")
    assert_problem(
        c.post("/v1/fits", json=body, headers={"Authorization": "Bearer nope-nope-1"}),
        401,
        "invalid api key",
    )
    assert_problem(c.post("/v1/fits", json=body, headers=read), 403, "fit")
    r = c.post("/v1/fits", json=body, headers=fit)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert c.get(f"/v1/fits/{sid}", headers=read).status_code == 200
    assert_problem(c.get(f"/v1/fits/{sid}"), 401, "api key")
    shapes, faces = tube_shapes(((0.8, 0.1),))
    vj = {"vertices": shapes[0].tolist()}
    assert_problem(c.post(f"/v1/models/{mid}/project", json=vj), 401, "api key")
    assert_problem(c.post(f"/v1/models/{mid}/project", json=vj, headers=read), 403, "fit")
    assert c.post(f"/v1/models/{mid}/project", json=vj, headers=fit).status_code == 200
    rec = {"alpha": [0, 0, 0, 0], "rho": 1}
    assert_problem(c.post(f"/v1/models/{mid}/reconstruct", json=rec), 401, "api key")
    assert_problem(
        c.post(
            f"/v1/models/{mid}/edit",
            json={"handle_ids": [0, 1, 2], "handle_positions": [[0, 0, 0]] * 3},
            headers=read,
        ),
        403,
        "fit",
    )

    # WebSocket: refused without a key or with a read key (1008 at the handshake); ?token= works
    for token in (None, "reader-key-1", "wrong-key-123"):
        with pytest.raises(InvalidStatus):
            with connect(ws_url(srv, sid, token), open_timeout=30) as ws:
                ws.recv(timeout=10)
    frames = motion(2, layout_ids())
    replies = stream(srv, sid, frames, token="fitter-key-1")
    assert [r["frame"] for r in replies] == [0, 1]
    assert c.get("/healthz").status_code == 200
    # no key reaches the log, though the stream's travelled in its URL (?token=)
    log = srv.log()
    assert "stream?token=<redacted>" in log
    for key in (*keys, "wrong-key-123"):
        assert key not in log, key


def test_the_markers_received_are_kept_and_served(server, client, built):
    """Every frame's markers are stored as received (WebSocket and batches), served by
    GET /v1/fits/{id}/markers (and the Python client), and lie where the played frames are."""
    mid = built["model_id"]
    ids = layout_ids(seed=31)
    sid = new_session(client, mid, ids)["id"]
    try:
        _markers_round_trip(server, client, sid, ids)
    finally:  # the session model stays deletable for the tests after this one
        assert client.delete(f"/v1/fits/{sid}").status_code == 204


def _markers_round_trip(server, client, sid, ids):
    frames = motion(4, ids, seed=31)
    with connect(ws_url(server, sid), open_timeout=30) as ws:
        for x in frames[:2]:
            ws.send(np.ascontiguousarray(x, dtype="<f8").tobytes())
            assert "frame" in json.loads(ws.recv(timeout=120))
    r = client.post(f"/v1/fits/{sid}/frames", json={"frames": frames[2:].tolist()})
    assert r.status_code == 200, r.text

    r = client.get(f"/v1/fits/{sid}/markers")
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["start"], body["stop"]) == (0, 4)
    np.testing.assert_array_equal(np.array(body["markers"]), frames)  # exact, as sent
    part = client.get(f"/v1/fits/{sid}/markers", params={"start": 1, "stop": 3}).json()
    np.testing.assert_array_equal(np.array(part["markers"]), frames[1:3])
    r = client.get(f"/v1/fits/{sid}/markers", params={"start": 2, "stop": 9})
    assert_problem(r, 422, "out of range", "4 frames")

    from shellpga_client import Client

    with Client(server.url) as c:
        got = c.markers(sid)
    assert got.shape == (4, L, 3) and np.array_equal(got, frames)

    # the played frames are placed in the markers' frame: the markers sit on their sites
    mesh = client.get(f"/v1/fits/{sid}/frames/3/mesh", params={"format": "json"}).json()
    sites = np.asarray(mesh["vertices"])[ids]
    rms = client.get(f"/v1/fits/{sid}/sequence").json()["frames"][3]["marker_rms"]
    assert np.sqrt(np.mean(np.sum((sites - frames[3]) ** 2, axis=1))) == pytest.approx(
        rms, rel=1e-6
    )
