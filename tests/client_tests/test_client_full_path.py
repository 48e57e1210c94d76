"""The real client against a real server, the whole path: a dataset uploaded from files, a model
built with progress, model listing and files, the mean, projection (arrays and a file),
reconstruction, editing, 50 frames streamed over WebSocket and the same 50 over gRPC (equal
alphas), a batch, the sequence (JSON and .npz) and frame meshes (arrays and trimesh)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from service_tests.helpers import BUILD, GRID, TUBES, mesh_bytes, tube_shapes
from service_tests.test_service_fits import HELD_OUT_TUBE, layout_ids, motion

#: Frames of each stream (the issue's figure; fitting costs about 1 s a frame here).
FRAMES = 50

#: |alpha_ws - alpha_grpc| allowed. Both streams run the same Fitter code in the same server
#: process on bit-identical frames (float64 binary over WebSocket, packed doubles over gRPC),
#: each session starting cold and warm-starting from its own previous frame, so the results are
#: equal up to the round-off of the solvers' threaded reductions; 1e-9 is far below the Newton
#: tolerance (1e-8 on gradients) yet above the last-bit differences such reductions may leave.
ALPHA_TOL = 1e-9


@pytest.fixture(scope="module")
def held_out():
    shapes, faces = tube_shapes((HELD_OUT_TUBE,))
    return shapes[0], faces


@pytest.fixture(scope="module")
def streams(client, built):
    """The same 50 frames streamed over WebSocket (a REST session) and over gRPC (a session the
    stream opens): {"ids", "frames", "ws", "grpc", "ws_session", "grpc_session"}."""
    model = built["model"]
    ids = layout_ids()
    frames = motion(FRAMES, ids)
    session = client.create_fit(model, vertex_ids=ids, gamma=1.0)
    with client.stream_websocket(session, frames) as s:
        ws = s.collect()
    g = client.stream_grpc(iter(frames), model=model.id, vertex_ids=ids, gamma=1.0)
    grpc_results = g.collect()
    return {
        "ids": ids,
        "frames": frames,
        "ws": ws,
        "grpc": grpc_results,
        "ws_session": session,
        "grpc_session": g.session_id,
    }


def test_dataset_and_build_with_progress(client, built, tube_dir):
    dataset, model, seen = built["dataset"], built["model"], built["seen"]
    assert dataset.n == len(TUBES) and dataset.vertices == GRID[0] * GRID[1]
    assert dataset.files == [f"tube{i}.ply" for i in range(len(TUBES))]
    assert client.get_dataset(dataset.id) == dataset
    # the callback saw the job move forward and end succeeded
    assert seen and seen[-1].state == "succeeded" and seen[-1].model_id == model.id
    fractions = [j.progress for j in seen]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    assert model.J == BUILD["J"] and model.K == BUILD["K"] and model.n == len(TUBES)
    assert model.eigenvalues is not None and model.eigenvalues.shape == (len(TUBES),)
    assert client.get_model("tubes") == model  # by its unique name
    assert model.id in [m.id for m in client.list_models()]
    job = client.get_job(seen[-1].id)
    assert job.done and job.kind == "build"
    # waiting on a finished job by polling, with a tqdm bar, returns it at once
    assert client.wait_job(job.id, events=False, progress=True).state == "succeeded"


def test_model_file_round_trip_and_mean(client, built, tmp_path):
    model = built["model"]
    data = client.download_model(model, tmp_path / "m.spga")
    assert (tmp_path / "m.spga").read_bytes() == data and len(data) == model.raw["bytes"]
    again = client.upload_model(tmp_path / "m.spga")
    assert again.id == model.id  # content-addressed: the same model
    mean = client.mean(model)
    assert mean.vertices.shape == (model.vertices, 3) and mean.faces.shape[1] == 3
    tri = client.mean(model, as_trimesh=True)
    np.testing.assert_array_equal(tri.vertices, mean.vertices)
    np.testing.assert_array_equal(tri.faces, mean.faces)
    p1 = client.variation(model, 1, t=0.0)
    np.testing.assert_allclose(p1.vertices, mean.vertices, atol=1e-9)  # t = 0: the mean
    client.download_mean(model, tmp_path / "mean.ply")
    assert (tmp_path / "mean.ply").read_bytes().startswith(b"ply")


def test_project_reconstruct_edit(client, built, held_out, tmp_path):
    model = built["model"]
    x, faces = held_out
    p = client.project(model, x, return_mesh=True)
    assert p.alpha.shape == (2 * model.J,) and 0 < p.rho <= 1
    assert p.residual < p.mean_residual and not p.fell_back_to_mean
    assert p.rigid.shape == (4, 4) and p.vertices.shape == x.shape
    path = tmp_path / "held_out.ply"
    path.write_bytes(mesh_bytes(x, faces))
    from_file = client.project(model, file=path)
    np.testing.assert_allclose(from_file.alpha, p.alpha, atol=1e-7)
    assert from_file.vertices is None
    # the vertex metric, as JSON and as a file: one result, its distance below the mean's
    v = client.project(model, x, metric="vertex")
    v_file = client.project(model, file=path, metric="vertex")
    np.testing.assert_allclose(v_file.alpha, v.alpha, atol=1e-7)
    assert v.metric == v.raw["metric"] == "vertex" and p.metric == "energy"
    assert v.vertex_distance < v.mean_vertex_distance and p.vertex_distance is None
    # over gRPC: the same projections
    g = client.grpc.project(model, x, return_mesh=True)
    np.testing.assert_allclose(g.alpha, p.alpha, atol=1e-7)
    np.testing.assert_allclose(g.vertices, p.vertices, atol=1e-6)
    assert g.metric == "energy" and g.vertex_distance is None
    gv = client.grpc.project(model, x, metric="vertex")
    np.testing.assert_allclose(gv.alpha, v.alpha, atol=1e-7)
    assert gv.metric == "vertex"
    assert gv.vertex_distance == pytest.approx(v.vertex_distance, rel=1e-6)
    assert gv.mean_vertex_distance == pytest.approx(v.mean_vertex_distance, rel=1e-6)

    rec = client.reconstruct(model, p.alpha, p.rho)
    assert rec.vertices.shape == x.shape
    placed = rec.vertices @ p.rigid[:3, :3].T + p.rigid[:3, 3]
    np.testing.assert_allclose(placed, p.vertices, atol=1e-6)
    g_rec = client.grpc.reconstruct(model, p.alpha, p.rho)
    np.testing.assert_allclose(g_rec.vertices, rec.vertices, atol=1e-12)

    ids = layout_ids(seed=3, L=10)
    e = client.edit(model, ids, x[ids])
    np.testing.assert_allclose(e.mesh.vertices[ids], x[ids], atol=1e-9)
    assert e.alpha.shape == (2 * model.J,) and e.projection.vertices.shape == x.shape


def test_streams_over_websocket_and_grpc_agree(client, built, streams):
    model = built["model"]
    ws, grpc_results = streams["ws"], streams["grpc"]
    assert [f.frame for f in ws] == list(range(FRAMES))
    assert [f.frame for f in grpc_results] == list(range(FRAMES))
    worst = max(
        float(np.abs(g.alpha - w.alpha).max()) for w, g in zip(ws, grpc_results, strict=True)
    )
    print(f"\nmax |alpha_ws - alpha_grpc| over {FRAMES} frames: {worst:.3g}")
    size = float(np.linalg.norm(np.ptp(client.mean(model).vertices, axis=0)))
    for w, g in zip(ws, grpc_results, strict=True):
        assert w.alpha.shape == (2 * model.J,) and w.rigid.shape == (4, 4)
        assert w.marker_rms < 0.05 * size
        np.testing.assert_allclose(g.alpha, w.alpha, rtol=0, atol=ALPHA_TOL)
        assert g.rho == pytest.approx(w.rho, abs=ALPHA_TOL)
        assert g.marker_rms == pytest.approx(w.marker_rms, abs=1e-9)
        np.testing.assert_allclose(g.rigid, w.rigid, atol=1e-8)
    # the gRPC session is a REST session like any other
    info = client.get_fit(streams["grpc_session"])
    assert (
        info.frames == FRAMES and info.model_id == model.id and info.markers == len(streams["ids"])
    )
    assert streams["grpc_session"] in [s.id for s in client.list_fits(model)]


def test_sequence_and_frame_meshes(client, streams):
    sid, ws, frames, ids = (
        streams["ws_session"].id,
        streams["ws"],
        streams["frames"],
        streams["ids"],
    )
    seq = client.sequence(sid)
    assert seq.frames == FRAMES and seq.session_id == sid
    np.testing.assert_array_equal(seq.alpha, np.stack([f.alpha for f in ws]))
    np.testing.assert_array_equal(seq.rho, [f.rho for f in ws])
    npz = client.sequence(sid, format="npz")
    np.testing.assert_array_equal(npz.alpha, seq.alpha)
    np.testing.assert_array_equal(npz.rigid, seq.rigid)
    assert npz.model_id == seq.model_id and npz.meta["frames"] == FRAMES
    for k in (0, FRAMES - 1):
        mesh = client.frame_mesh(sid, k)
        rms = float(np.sqrt(np.mean(np.sum((mesh.vertices[ids] - frames[k]) ** 2, axis=1))))
        assert rms <= 1.5 * ws[k].marker_rms + 1e-9, (k, rms, ws[k].marker_rms)
    tri = client.frame_mesh(sid, 3, as_trimesh=True)
    assert tri.vertices.shape == (GRID[0] * GRID[1], 3) and len(tri.faces) > 0
    # the gRPC session's sequence equals the WebSocket session's (same frames, same fits)
    g = client.sequence(streams["grpc_session"])
    np.testing.assert_allclose(g.alpha, seq.alpha, rtol=0, atol=ALPHA_TOL)


def test_batch_and_grpc_resume_continue_a_session(client, built, streams):
    """A REST batch of the first frames in a new session equals the stream's first frames; a
    gRPC stream resuming that session appends with the next indices."""
    model, frames, ids, ws = built["model"], streams["frames"], streams["ids"], streams["ws"]
    session = client.create_fit(model, vertex_ids=ids)
    batch = client.fit_frames(session, frames[:2])
    assert [f.frame for f in batch] == [0, 1]
    for b, w in zip(batch, ws[:2], strict=True):
        np.testing.assert_allclose(b.alpha, w.alpha, rtol=0, atol=ALPHA_TOL)
    resumed = client.stream(session, frames[2:3], protocol="grpc", return_vertices=True)
    assert resumed.session_id == session.id
    (third,) = resumed.collect()
    assert third.frame == 2 and third.vertices.shape == (GRID[0] * GRID[1], 3)
    np.testing.assert_allclose(third.alpha, ws[2].alpha, rtol=0, atol=ALPHA_TOL)
    assert client.get_fit(session).frames == 3
    client.delete_fit(session)


def test_tracking_sessions_over_rest_and_grpc(client, built, streams):
    """tracking_radius reaches the session from both transports: the same frames tracked."""
    model, frames, ids = built["model"], streams["frames"][:4], streams["ids"]
    session = client.create_fit(model, vertex_ids=ids, tracking_radius=0.01)
    assert session.tracking_radius == 0.01
    rest = client.fit_frames(session, frames)
    grpc = client.stream_grpc(
        iter(frames), model=model.id, vertex_ids=ids, tracking_radius=0.01
    ).collect()
    assert [f.tracked for f in rest] == [f.tracked for f in grpc]
    assert not rest[0].tracked and any(f.tracked for f in rest)
    for a, b in zip(rest, grpc, strict=True):
        assert (a.rounds == 0) == a.tracked
        np.testing.assert_allclose(a.alpha, b.alpha, rtol=0, atol=ALPHA_TOL)
    final = client.wait_fit_final(session, timeout=300)  # the provisional frames refined
    over_grpc = client.grpc.get_fit(session)
    assert final.final and over_grpc.final and over_grpc.frames == final.frames == 4
    assert over_grpc.tracking_radius == 0.01 and over_grpc.provisional_frames == 0
    client.delete_fit(session)


def test_async_client(server, built, streams):
    from shellpga_client import AsyncClient

    model, frames, ws = built["model"], streams["frames"], streams["ws"]

    async def main():
        async with AsyncClient(server.url, timeout=300.0) as c:
            assert (await c.health())["status"] == "ok"
            got = await c.get_model(model.id)
            assert got == model and model.id in [m.id for m in await c.list_models()]
            session = await c.create_fit(model, vertex_ids=streams["ids"])
            stream = await c.stream_websocket(session, frames[:3], window=2)
            results = [f async for f in stream]
            seq = await c.sequence(session)
            await c.delete_fit(session)
            return results, seq

    results, seq = asyncio.run(main())
    assert [f.frame for f in results] == [0, 1, 2] and seq.frames == 3
    for a, w in zip(results, ws[:3], strict=True):
        np.testing.assert_allclose(a.alpha, w.alpha, rtol=0, atol=ALPHA_TOL)
