"""The gRPC service against a real server (uvicorn subprocess, gRPC on a free port, the demo
tube model, API keys on): models, projection and reconstruction against REST, a fit stream read
back over REST, resume, a client that disconnects mid-stream, playback against REST's (the
server's and the Python client's), status codes of bad input and bad keys, health checking and
reflection; a keyless server serving loopback clients; a port taken.
"""

from __future__ import annotations

import queue
import time

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from shellpga.api.grpc_stubs import shellpga_pb2 as pb
from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc

from .helpers import tube_shapes
from .test_service_fits import HELD_OUT_TUBE, L, layout_ids, motion

FIT_KEY = "grpc-fit-key-0001"
READ_KEY = "grpc-read-key-0001"
FIT = (("authorization", f"Bearer {FIT_KEY}"),)
READ = (("authorization", f"Bearer {READ_KEY}"),)
DEMO = "demo-tubes"
#: The gRPC server's receive limit (SHELLPGA_MAX_UPLOAD_BYTES): a 192-vertex mesh is ~5 kB.
LIMIT = 100_000
#: The server's playback limit (SHELLPGA_MAX_PLAYBACK_FRAMES): below the `fitted` session's frames.
PLAYBACK_LIMIT = 5
SERVICE = "shellpga.v1.ShellPGA"


@pytest.fixture(scope="module")
def server(make_server):
    """An auth-enabled server with the demo model, built at start (waited for)."""
    s = make_server(
        "grpc",
        SHELLPGA_DEMO="1",
        SHELLPGA_API_KEYS=f"{FIT_KEY}:fit,{READ_KEY}:read",
        SHELLPGA_MAX_UPLOAD_BYTES=LIMIT,
        SHELLPGA_MAX_PLAYBACK_FRAMES=PLAYBACK_LIMIT,
    )
    s.client.headers["authorization"] = f"Bearer {FIT_KEY}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        r = s.client.get(f"/v1/models/{DEMO}")
        if r.status_code == 200:
            return s
        assert r.status_code == 404, r.text
        time.sleep(0.5)
    raise AssertionError(f"the demo model was not built in time:\n{s.log()[-3000:]}")


@pytest.fixture(scope="module")
def rest(server) -> httpx.Client:
    return server.client


@pytest.fixture(scope="module")
def channel(server):
    ch = grpc.insecure_channel(server.grpc_target)
    grpc.channel_ready_future(ch).result(timeout=30)
    yield ch
    ch.close()


@pytest.fixture(scope="module")
def stub(channel) -> pb_grpc.ShellPGAStub:
    return pb_grpc.ShellPGAStub(channel)


@pytest.fixture(scope="module")
def demo(rest) -> dict:
    return rest.get(f"/v1/models/{DEMO}").json()


def status_of(call) -> tuple[grpc.StatusCode, str, str | None]:
    """(code, details, shellpga-code) of a call that must fail."""
    with pytest.raises(grpc.RpcError) as info:
        call()
    err = info.value
    codes = dict(err.trailing_metadata() or ())
    return err.code(), err.details(), codes.get("shellpga-code")


def open_request(model_id=DEMO, ids=None, **extra) -> pb.FitRequest:
    layout = pb.MarkerLayout(vertex_ids=ids or layout_ids())
    return pb.FitRequest(open=pb.OpenFit(model_id=model_id, layout=layout, gamma=1.0, **extra))


def frame_request(x, **extra) -> pb.FitRequest:
    return pb.FitRequest(frame=pb.Frame(markers=np.asarray(x, dtype=float).ravel(), **extra))


def stream_all(stub, requests, metadata=FIT) -> list[pb.FitReply]:
    return list(stub.FitStream(iter(requests), metadata=metadata, timeout=300))


# --- health, reflection, models ------------------------------------------------------------------


def test_health_serving_without_key(channel):
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", SERVICE):
        reply = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_reflection_lists_and_describes_the_service(channel):
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    requests = [
        reflection_pb2.ServerReflectionRequest(list_services=""),
        reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE),
    ]
    listed, described = list(refl.ServerReflectionInfo(iter(requests), timeout=10))
    names = {s.name for s in listed.list_services_response.service}
    assert {SERVICE, "grpc.health.v1.Health"} <= names
    from google.protobuf import descriptor_pb2

    files = [
        descriptor_pb2.FileDescriptorProto.FromString(b)
        for b in described.file_descriptor_response.file_descriptor_proto
    ]
    proto = next(f for f in files if f.package == "shellpga.v1")
    assert [m.name for m in proto.service[0].method] == [
        "FitStream",
        "Project",
        "Reconstruct",
        "GetModel",
        "ListModels",
        "GetFitSession",
        "PlayFrames",
    ]


def test_models_match_rest(stub, rest, demo):
    listed = stub.ListModels(pb.ListModelsRequest(), metadata=READ, timeout=30)
    assert [m.id for m in listed.models] == [
        m["id"] for m in rest.get("/v1/models").json()["models"]
    ]
    info = stub.GetModel(pb.GetModelRequest(model_id=DEMO), metadata=READ, timeout=30)
    assert info == next(m for m in listed.models if m.id == demo["id"])
    for field in ("id", "name", "n", "vertices", "coarse_vertices", "faces", "K", "J", "source"):
        assert getattr(info, field) == demo[field], field
    assert info.created == demo["created"]
    np.testing.assert_array_equal(info.eigenvalues, demo["eigenvalues"])
    by_id = stub.GetModel(pb.GetModelRequest(model_id=demo["id"]), metadata=READ, timeout=30)
    assert by_id == info


def test_project_and_reconstruct_match_rest(stub, rest, demo):
    shapes, faces = tube_shapes((HELD_OUT_TUBE,))
    x = shapes[0]
    req = pb.ProjectRequest(model_id=DEMO, vertices=x.ravel(), return_mesh=True)
    proj = stub.Project(req, metadata=FIT, timeout=120)
    r = rest.post(f"/v1/models/{DEMO}/project", json={"vertices": x.tolist()})
    assert r.status_code == 200, r.text
    ref = r.json()
    assert len(proj.alpha) == 2 * demo["J"] and 0 < proj.rho <= 1
    np.testing.assert_allclose(proj.alpha, ref["alpha"], atol=1e-7)
    np.testing.assert_allclose(proj.rho, ref["rho"], atol=1e-7)
    assert proj.residual < proj.mean_residual and not proj.fell_back_to_mean
    assert proj.metric == "energy" and not proj.HasField("vertex_distance")
    aligned = np.asarray(proj.vertices).reshape(-1, 3)
    assert aligned.shape == x.shape

    body = {"alpha": list(proj.alpha), "rho": proj.rho}
    mesh = stub.Reconstruct(pb.ReconstructRequest(model_id=DEMO, **body), metadata=FIT, timeout=60)
    r = rest.post(f"/v1/models/{DEMO}/reconstruct?format=json", json=body)
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.reshape(mesh.vertices, (-1, 3)), r.json()["vertices"], atol=1e-12)
    np.testing.assert_array_equal(np.reshape(mesh.faces, (-1, 3)), faces)
    # the projected mesh is the reconstruction moved by the projection's rigid motion
    rigid = np.reshape(proj.rigid, (4, 4))
    placed = np.reshape(mesh.vertices, (-1, 3)) @ rigid[:3, :3].T + rigid[:3, 3]
    np.testing.assert_allclose(placed, aligned, atol=1e-9)
    coarse = stub.Reconstruct(
        pb.ReconstructRequest(model_id=DEMO, level="coarse", **body), metadata=FIT, timeout=60
    )
    assert len(coarse.vertices) == 3 * demo["coarse_vertices"]


# --- fit streams ---------------------------------------------------------------------------------

N_FRAMES = 6


@pytest.fixture(scope="module")
def fitted(stub):
    """A session opened and fitted over gRPC: (session id, its frame replies, the frames)."""
    ids = layout_ids(3)
    frames = motion(N_FRAMES, ids, seed=3)
    requests = [open_request(ids=ids)]
    requests += [frame_request(x, return_vertices=(i == 0)) for i, x in enumerate(frames)]
    replies = stream_all(stub, requests)
    assert replies[0].WhichOneof("reply") == "session_id"
    return replies[0].session_id, [r.frame for r in replies[1:]], frames, ids


def test_fit_stream_is_the_rest_sequence(fitted, rest, demo):
    session_id, fits, frames, ids = fitted
    assert [f.frame for f in fits] == list(range(N_FRAMES))
    r = rest.get(f"/v1/fits/{session_id}/sequence")
    assert r.status_code == 200, r.text
    seq = r.json()
    assert seq["model_id"] == demo["id"] and len(seq["frames"]) == N_FRAMES
    for fit, stored in zip(fits, seq["frames"], strict=True):
        assert fit.frame == stored["frame"]
        assert list(fit.alpha) == stored["alpha"] and fit.rho == stored["rho"]
        assert np.reshape(fit.rigid, (4, 4)).tolist() == stored["rigid"]
        assert fit.marker_rms == stored["marker_rms"]
        assert fit.rounds >= 1 and fit.seconds > 0 and fit.fit_rms > 0
    # the frames fit their markers
    size = np.ptp(frames.reshape(-1, 3), axis=0).max()
    assert max(f.marker_rms for f in fits) < 0.05 * size
    # frame 0 came with its mesh: the REST frame mesh, on the markers
    assert all(len(f.vertices) == 0 for f in fits[1:])
    r = rest.get(f"/v1/fits/{session_id}/frames/0/mesh?format=json")
    assert r.status_code == 200, r.text
    v0 = np.reshape(fits[0].vertices, (-1, 3))
    np.testing.assert_allclose(v0, r.json()["vertices"], atol=1e-12)
    rms = np.sqrt(np.mean(np.sum((v0[ids] - frames[0]) ** 2, axis=1)))
    assert rms <= 1.5 * fits[0].marker_rms + 1e-9, (rms, fits[0].marker_rms)
    info = rest.get(f"/v1/fits/{session_id}").json()
    assert info["frames"] == N_FRAMES and info["markers"] == L


def test_resume_continues_the_session(fitted, stub, rest):
    session_id, fits, frames, _ = fitted
    more = [pb.FitRequest(resume=pb.ResumeFit(session_id=session_id))]
    more += [frame_request(x) for x in frames[-2:][::-1]]
    replies = stream_all(stub, more)
    assert replies[0].session_id == session_id
    assert [r.frame.frame for r in replies[1:]] == [N_FRAMES, N_FRAMES + 1]
    seq = rest.get(f"/v1/fits/{session_id}/sequence").json()
    assert [f["frame"] for f in seq["frames"]] == list(range(N_FRAMES + 2))
    assert seq["frames"][N_FRAMES + 1]["alpha"] == list(replies[2].frame.alpha)
    # frame N+1 repeats frame N-2's markers: near its first fit
    np.testing.assert_allclose(replies[2].frame.alpha, fits[-2].alpha, atol=0.05)


def test_tracking_radius_reaches_the_session(stub, rest):
    ids = layout_ids(4)
    frames = motion(40, ids, seed=4)[:4]  # small steps: frames within the radius
    replies = stream_all(
        stub, [open_request(ids=ids, tracking_radius=0.01)] + [frame_request(x) for x in frames]
    )
    info = rest.get(f"/v1/fits/{replies[0].session_id}").json()
    assert info["tracking_radius"] == 0.01
    fits = [r.frame for r in replies[1:]]
    assert not fits[0].tracked and any(f.tracked for f in fits[1:])
    assert all((f.rounds == 0) == f.tracked for f in fits)
    sid = replies[0].session_id
    # the session's state over gRPC is REST's (wait until the refits, if any, are done)
    deadline = time.monotonic() + 300
    while not (
        got := stub.GetFitSession(pb.GetFitSessionRequest(session_id=sid), metadata=READ)
    ).final:
        assert time.monotonic() < deadline and got.provisional_frames >= 1, got
        time.sleep(0.2)
    info = rest.get(f"/v1/fits/{sid}").json()
    assert got.id == sid and got.frames == info["frames"] == 4 and got.final and info["final"]
    assert got.has_tracking_radius and got.tracking_radius == 0.01 and got.markers == len(ids)
    assert got.provisional_frames == info["provisional_frames"] == 0
    code, details, rest_code = status_of(
        lambda: stub.GetFitSession(pb.GetFitSessionRequest(session_id="0" * 32), metadata=READ)
    )
    assert code == grpc.StatusCode.NOT_FOUND and "fit session" in details


def test_disconnect_mid_stream_keeps_the_fitted_frames(stub, rest):
    ids = layout_ids(3)
    frames = motion(N_FRAMES, ids, seed=3)  # the `fitted` motion: quick solves
    outbox: queue.Queue = queue.Queue()
    outbox.put(open_request(ids=ids))

    def requests():
        while (item := outbox.get()) is not None:
            yield item

    call = stub.FitStream(requests(), metadata=FIT, timeout=300)
    session_id = next(call).session_id
    fitted = []
    for x in frames[:3]:
        outbox.put(frame_request(x))
        fitted.append(next(call).frame)
    outbox.put(frame_request(frames[3]))  # read by the server, being fitted: then we go away
    time.sleep(0.5)
    call.cancel()
    outbox.put(None)
    with pytest.raises(grpc.RpcError) as info:
        next(call)
    assert info.value.code() == grpc.StatusCode.CANCELLED

    # the session is free again once the frame in flight (if the server had read it) is
    # finished: a resumed stream waits for it and goes on after every stored frame
    resume = pb.FitRequest(resume=pb.ResumeFit(session_id=session_id))
    replies = stream_all(stub, [resume, frame_request(frames[4])])
    k = replies[1].frame.frame
    assert k in (3, 4), k
    seq = rest.get(f"/v1/fits/{session_id}/sequence").json()
    assert [f["frame"] for f in seq["frames"]] == list(range(k + 1))
    # every frame the client was told about is stored as it was sent
    for fit, stored in zip(fitted, seq["frames"][:3], strict=True):
        assert list(fit.alpha) == stored["alpha"] and fit.rho == stored["rho"]
    assert seq["frames"][k]["alpha"] == list(replies[1].frame.alpha)


# --- playback ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def smooth(stub) -> str:
    """A session of small steps, so that playback interpolates (the `fitted` motion's steps are
    too large for any frame but a keyframe): its id; PLAYBACK_LIMIT + 2 frames."""
    ids = layout_ids(3)
    frames = motion(80, ids, seed=3)[: PLAYBACK_LIMIT + 2]
    replies = stream_all(stub, [open_request(ids=ids)] + [frame_request(x) for x in frames])
    return replies[0].session_id


def play(stub, session_id, metadata=READ, **fields):
    """(header, frames) of a PlayFrames call: the first reply the header, every later one a frame."""
    request = pb.PlayFramesRequest(session_id=session_id, **fields)
    replies = list(stub.PlayFrames(request, metadata=metadata, timeout=120))
    assert replies[0].WhichOneof("reply") == "header"
    assert all(r.WhichOneof("reply") == "frame" for r in replies[1:])
    return replies[0].header, [r.frame for r in replies[1:]]


def rest_play(rest, session_id, **params):
    """REST's playback of the same range, in float64 (`PlayedFrames`)."""
    from shellpga_client import PlayedFrames

    r = rest.get(f"/v1/fits/{session_id}/frames", params={**params, "dtype": "float64"})
    assert r.status_code == 200, r.text
    return PlayedFrames.from_bytes(r.content)


def test_play_frames_is_the_rest_playback(smooth, stub, rest):
    session_id = smooth
    n = PLAYBACK_LIMIT + 2
    interpolated = 0
    for fields in [
        {"start": 1, "stop": 5, "level": "full", "tolerance": 1e-3},
        {"start": 0, "stop": 4, "level": "coarse", "tolerance": 0.0},
        {"start": n - 3},  # to the last frame, at the defaults (full, 1e-3)
    ]:
        header, frames = play(stub, session_id, **fields)
        ref = rest_play(rest, session_id, **fields)
        for key in ("session_id", "start", "stop", "frames", "vertices", "level", "tolerance"):
            assert getattr(header, key) == ref.header[key], (fields, key)
        assert [f.frame for f in frames] == ref.frames.tolist()
        assert [f.exact for f in frames] == ref.exact.tolist()
        assert [f.error for f in frames] == ref.error.tolist()
        between = sum(not f.exact for f in frames)
        assert between == 0 or fields.get("tolerance") != 0.0
        interpolated += between
        vertices = np.stack([np.reshape(f.vertices, (-1, 3)) for f in frames])
        np.testing.assert_array_equal(vertices, ref.vertices)
        # the header's faces: the level's mesh, as a frame's mesh has them
        mesh = rest.get(
            f"/v1/fits/{session_id}/frames/{header.start}/mesh",
            params={"format": "json", "level": header.level},
        ).json()
        assert np.reshape(header.faces, (-1, 3)).tolist() == mesh["faces"]
        assert header.vertices == len(mesh["vertices"])
    assert interpolated  # frames between keyframes, compared too


def test_play_frames_refuses_what_rest_refuses(smooth, stub, rest):
    session_id = smooth
    n = PLAYBACK_LIMIT + 2
    for fields, words in [
        ({"start": 0, "stop": n + 1}, "out of range"),
        ({"start": 3, "stop": 3}, "out of range"),
        ({"start": 4, "stop": 2}, "out of range"),
        ({"start": n}, "out of range"),
        ({"start": 0}, "max_playback_frames"),  # the whole session: over the limit
        ({"start": -1}, "start"),
        ({"level": "fine"}, "level: Input should be 'coarse' or 'full'"),
        ({"tolerance": -1.0}, "tolerance"),
        ({"tolerance": 2.0}, "tolerance"),
        ({"tolerance": float("nan")}, "tolerance: Input should be a finite number"),
    ]:
        code, details, _ = status_of(lambda f=fields: play(stub, session_id, **f))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and words in details, (fields, details)
        r = rest.get(f"/v1/fits/{session_id}/frames", params=fields)
        # REST's message (its validation errors name the field as query.<field>)
        assert r.status_code == 422 and r.json()["detail"].endswith(details), (fields, r.text)
    code, details, rest_code = status_of(lambda: play(stub, "0" * 32))
    assert code == grpc.StatusCode.NOT_FOUND and "fit session" in details
    assert rest_code == "not_found"
    code, _, _ = status_of(lambda: play(stub, session_id, metadata=()))
    assert code == grpc.StatusCode.UNAUTHENTICATED


def test_python_client_plays_frames_as_rest(server, smooth, stub):
    from shellpga_client import Client, GrpcClient, InvalidInput, NotFound, PlayedFrames

    session_id = smooth
    args = (session_id, 0, 5)
    options = {"level": "coarse", "tolerance": 1e-3}
    with (
        Client(server.url, api_key=READ_KEY) as c,
        GrpcClient(server.grpc_target, api_key=READ_KEY) as g,
    ):
        ref = c.play_frames(*args, **options, dtype="float64")
        got = g.play_frames(*args, **options)
        assert isinstance(got, PlayedFrames) and got.header.items() <= ref.header.items()
        assert set(ref.header) - set(got.header) == {"format", "version", "record_bytes"}
        for name in ("frames", "exact", "error", "vertices"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
        assert ref.faces is None and got.faces.shape[1] == 3 and not got.exact.all()
        with g.play_stream(*args, **options) as stream:
            assert stream.header == got.header and stream.session_id == session_id
            np.testing.assert_array_equal(stream.faces, got.faces)
            first = next(stream)
            assert first.frame == 0 and first.exact and first.error == 0.0
            np.testing.assert_array_equal(first.vertices, got.vertices[0])
        # left after one frame: the plan is free again (its lock released), within the deadline
        assert len(play(stub, session_id, start=0, stop=5, **options)[1]) == 5
        with pytest.raises(NotFound):
            g.play_frames("0" * 32)
        with pytest.raises(InvalidInput, match="level"):
            g.play_frames(session_id, level="fine")


# --- errors --------------------------------------------------------------------------------------


def test_unknown_model_is_not_found(stub):
    code, details, rest_code = status_of(
        lambda: stub.GetModel(pb.GetModelRequest(model_id="no-such-model"), metadata=READ)
    )
    assert code == grpc.StatusCode.NOT_FOUND and "no-such-model" in details
    assert rest_code == "not_found"
    x = tube_shapes()[0][0]
    code, details, _ = status_of(
        lambda: stub.Project(pb.ProjectRequest(model_id="nope", vertices=x.ravel()), metadata=FIT)
    )
    assert code == grpc.StatusCode.NOT_FOUND and "nope" in details
    code, details, _ = status_of(lambda: stream_all(stub, [open_request("no-such-model")]))
    assert code == grpc.StatusCode.NOT_FOUND and "no-such-model" in details
    code, details, _ = status_of(
        lambda: stream_all(stub, [pb.FitRequest(resume=pb.ResumeFit(session_id="0" * 32))])
    )
    assert code == grpc.StatusCode.NOT_FOUND and "fit session" in details


def test_bad_frames_are_invalid_argument(stub, rest):
    x = motion(1, layout_ids())[0]
    # wrong marker count
    replies = []
    code, details, rest_code = status_of(
        lambda: replies.extend(
            stub.FitStream(iter([open_request(), frame_request(x[:-1])]), metadata=FIT)
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and rest_code == "marker_error"
    assert f"{L} markers" in details and f"{3 * (L - 1)} values" in details
    # the session was opened and stays, with no frame
    session_id = replies[0].session_id
    assert rest.get(f"/v1/fits/{session_id}").json()["frames"] == 0
    # NaN (a missing marker without allow_missing)
    bad = x.copy()
    bad[4] = np.nan
    resume = pb.FitRequest(resume=pb.ResumeFit(session_id=session_id))
    code, details, _ = status_of(lambda: stream_all(stub, [resume, frame_request(bad)]))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "nan" in details.lower()
    assert "marker 4" in details
    inf = x.copy()
    inf[2, 1] = np.inf
    code, details, _ = status_of(lambda: stream_all(stub, [resume, frame_request(inf)]))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "inf" in details
    assert rest.get(f"/v1/fits/{session_id}").json()["frames"] == 0
    # a stream must start with open or resume; a bad layout or gamma names the field
    code, details, _ = status_of(lambda: stream_all(stub, [frame_request(x)]))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "open" in details
    code, details, _ = status_of(lambda: stream_all(stub, [open_request(ids=[0, 1, 10**6])]))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and str(10**6) in details
    code, details, rest_code = status_of(
        lambda: stream_all(stub, [pb.FitRequest(open=pb.OpenFit(model_id=DEMO, gamma=-1))])
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "gamma" in details
    assert rest_code == "validation_error"


def test_bad_unary_input_is_invalid_argument(stub):
    x = tube_shapes()[0][0]
    code, details, _ = status_of(
        lambda: stub.Project(
            pb.ProjectRequest(model_id=DEMO, vertices=x[:-1].ravel()), metadata=FIT
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and f"{len(x) - 1} vertices" in details
    y = x.copy()
    y[7, 0] = np.nan
    code, details, _ = status_of(
        lambda: stub.Project(pb.ProjectRequest(model_id=DEMO, vertices=y.ravel()), metadata=FIT)
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "not finite" in details
    code, details, _ = status_of(
        lambda: stub.Project(
            pb.ProjectRequest(model_id=DEMO, vertices=x.ravel(), metric="euclid"), metadata=FIT
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "metric must be one of" in details
    code, details, _ = status_of(
        lambda: stub.Reconstruct(
            pb.ReconstructRequest(model_id=DEMO, alpha=[0.1, 0, 0, 0], rho=0), metadata=FIT
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "rho" in details
    code, details, _ = status_of(
        lambda: stub.Reconstruct(
            pb.ReconstructRequest(model_id=DEMO, alpha=[0.1], rho=1), metadata=FIT
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT


def test_oversized_message_is_resource_exhausted(stub):
    big = pb.ProjectRequest(model_id=DEMO, vertices=np.zeros(3 * (LIMIT // 24 + 1)))
    code, _, _ = status_of(lambda: stub.Project(big, metadata=FIT, timeout=30))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_keys(stub):
    request = pb.ListModelsRequest()
    code, details, rest_code = status_of(lambda: stub.ListModels(request))
    assert code == grpc.StatusCode.UNAUTHENTICATED and "missing api key" in details.lower()
    assert rest_code == "unauthorized"
    wrong = (("authorization", "Bearer not-a-key-at-all"),)
    code, details, _ = status_of(lambda: stub.ListModels(request, metadata=wrong))
    assert code == grpc.StatusCode.UNAUTHENTICATED and "invalid api key" in details.lower()
    code, _, _ = status_of(lambda: stream_all(stub, [open_request()], metadata=wrong))
    assert code == grpc.StatusCode.UNAUTHENTICATED
    code, details, _ = status_of(lambda: stream_all(stub, [open_request()], metadata=READ))
    assert code == grpc.StatusCode.PERMISSION_DENIED and "'fit' scope" in details
    assert stub.ListModels(request, metadata=READ).models  # the read key reads


# --- a keyless server, a taken port, the CLI -----------------------------------------------------


def test_keyless_server_serves_loopback_and_refuses_a_taken_port(make_server, server):
    local = make_server("grpc-local")
    with grpc.insecure_channel(local.grpc_target) as ch:
        reply = pb_grpc.ShellPGAStub(ch).ListModels(pb.ListModelsRequest(), timeout=30)
        assert list(reply.models) == []
        health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
    # SIGTERM: a clean shutdown (uvicorn re-raises the signal once it is done)
    assert local.stop() in (0, -15)
    log = local.log()
    assert "gRPC stopped" in log and "Application shutdown complete" in log, log[-2000:]
    assert log.index("gRPC stopped") < log.index("Application shutdown complete")

    # a second server on the first one's gRPC port refuses to start (no silent port sharing)
    port = server.grpc_target.rpartition(":")[2]
    with pytest.raises(RuntimeError, match="did not start") as info:
        # GRPC_VERBOSITY: gRPC's own "Address already in use" line would make Server retry
        make_server("grpc-taken", SHELLPGA_GRPC_PORT=port, GRPC_VERBOSITY="NONE")
    assert f"gRPC cannot listen on 127.0.0.1:{port}" in str(info.value)


def test_serve_flags():
    import argparse

    from shellpga.cli.serve_command import _add_arguments, settings_from_args

    parser = argparse.ArgumentParser()
    _add_arguments(parser)
    assert settings_from_args(parser.parse_args([])).grpc_port == 50051
    assert settings_from_args(parser.parse_args(["--grpc-port", "0"])).grpc_port == 0
    s = settings_from_args(parser.parse_args(["--no-grpc"]))
    assert not s.grpc_enabled


def test_grpc_off(tmp_path):
    """SHELLPGA_GRPC_ENABLED=false: the app starts without gRPC."""
    from fastapi.testclient import TestClient
    from shellpga.service.app import create_app
    from shellpga.service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, demo=False, grpc_enabled=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        assert app.state.services.grpc_port is None


def test_no_traceback_in_the_server_log(server):
    """The server's log holds no traceback of the gRPC calls above (errors are statuses)."""
    log = server.log()
    assert "Traceback" not in log, log[-3000:]


def test_status_codes_follow_the_rest_mapping():
    """A solve that fails on the input is REST's 422 solver_error, so INVALID_ARGUMENT here (the
    client raises InvalidInput on both transports); a server fault is INTERNAL without details."""
    from shellpga.core.errors import MarkerError, SolverError
    from shellpga.service.grpc_api.status import status_of

    code, message, rest_code = status_of(SolverError("rescaling failed"))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and rest_code == "solver_error"
    assert "rescaling failed" in message
    assert status_of(MarkerError("marker 3 is NaN"))[0] == grpc.StatusCode.INVALID_ARGUMENT
    code, message, rest_code = status_of(RuntimeError("secret path /etc"))
    assert code == grpc.StatusCode.INTERNAL and "/etc" not in message


def test_a_missing_marker_is_kept_missing(stub, rest):
    """A frame sent with allow_missing and a NaN row: stored and served with that marker null
    (REST's GET /v1/fits/{id}/markers; the Python client reads it back as NaN)."""
    ids = layout_ids(4)
    frames = motion(2, ids, seed=4)
    frames[1, 2] = np.nan
    requests = [open_request(ids=ids), frame_request(frames[0])]
    requests.append(frame_request(frames[1], allow_missing=True))
    replies = stream_all(stub, requests)
    sid = replies[0].session_id
    markers = rest.get(f"/v1/fits/{sid}/markers").json()["markers"]
    assert markers[1][2] is None and all(row is not None for row in markers[0])
    np.testing.assert_array_equal(np.array(markers[0]), frames[0])
    from shellpga_client import Client

    with Client(str(rest.base_url), api_key=FIT_KEY) as c:
        got = c.markers(sid)
    np.testing.assert_array_equal(got, frames)  # NaN where missing (equal_nan by default)
