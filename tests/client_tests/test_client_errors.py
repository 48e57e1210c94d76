"""The server's refusals reach the client's user as typed exceptions with the server's message,
over REST, WebSocket and gRPC: unknown ids, bad input (shapes, marker counts, NaN, parameters),
bodies over the limit, conflicts, cancelled jobs, an unreachable server, and API keys (missing,
wrong, without the scope) on a second server that requires them."""

from __future__ import annotations

import numpy as np
import pytest
from service_tests.helpers import BUILD, UPLOAD_LIMIT, Server, free_port
from service_tests.test_service_fits import layout_ids, motion
from shellpga_client import (
    Client,
    Conflict,
    Forbidden,
    InvalidInput,
    JobFailed,
    NotFound,
    ShellPGAError,
    TooLarge,
    Unauthorized,
    Unavailable,
)

UNKNOWN_MODEL = "0" * 64
UNKNOWN_ID = "0" * 32
KEYS = {"admin": "admin-key-0001", "fit": "fit-key-00001", "read": "read-key-0001"}


@pytest.fixture(scope="module")
def model(built):
    return built["model"]


@pytest.fixture(scope="module")
def frames():
    ids = layout_ids()
    return ids, motion(3, ids, seed=7)


def test_not_found_rest_and_grpc(client, model):
    with pytest.raises(NotFound) as e:
        client.get_model(UNKNOWN_MODEL)
    assert e.value.status == 404 and e.value.code == "not_found" and UNKNOWN_MODEL in str(e.value)
    with pytest.raises(NotFound):
        client.project(UNKNOWN_MODEL, np.zeros((4, 3)))
    with pytest.raises(NotFound):
        client.get_job(UNKNOWN_ID)
    with pytest.raises(NotFound):
        client.stream_websocket(UNKNOWN_ID, [np.zeros((12, 3))])
    with pytest.raises(NotFound) as e:
        client.grpc.get_model(UNKNOWN_MODEL)
    assert e.value.grpc_status == "NOT_FOUND" and e.value.detail
    with pytest.raises(NotFound):
        client.stream_grpc([np.zeros((12, 3))], model=UNKNOWN_MODEL, vertex_ids=layout_ids())
    with pytest.raises(NotFound) as last:
        client.stream_grpc([np.zeros((12, 3))], session=UNKNOWN_ID).collect()
    # every typed error is a ShellPGAError carrying the server's message
    assert isinstance(last.value, ShellPGAError) and last.value.detail


def test_invalid_input_rest(client, model, built):
    with pytest.raises(InvalidInput) as e:
        client.get_job("not-an-id")
    assert e.value.status == 422
    with pytest.raises(InvalidInput) as e:
        client.project(model, np.zeros((5, 3)))
    assert e.value.status == 422 and "5" in str(e.value)
    with pytest.raises(InvalidInput) as e:
        client.build_model(built["dataset"], K=0, wait=False)
    assert e.value.code == "validation_error" and any("K" in p["loc"] for p in e.value.errors)
    with pytest.raises(InvalidInput) as e:
        client.create_fit(model, vertex_ids=[0, 1, 10**6])
    assert "1000000" in str(e.value)


def test_bad_frames_websocket(client, model, frames):
    ids, x = frames
    session = client.create_fit(model, vertex_ids=ids)
    stream = client.stream_websocket(session, [x[0], x[1][:5]])
    first = next(stream)
    assert first.frame == 0
    with pytest.raises(InvalidInput) as e:
        next(stream)
    assert "12 markers" in str(e.value) and e.value.code == "marker_error"
    bad = x[1].copy()
    bad[3, 1] = np.nan
    with pytest.raises(InvalidInput) as e:
        client.stream_websocket(session, [bad]).collect()
    assert "nan" in str(e.value).lower() or "finite" in str(e.value).lower()
    assert client.get_fit(session).frames == 1  # the good frame stayed, the bad ones did not
    # a model with fit sessions is not deleted without force
    with pytest.raises(Conflict) as e:
        client.delete_model(model)
    assert e.value.status == 409 and "session" in str(e.value)
    client.delete_fit(session)


def test_bad_frames_grpc(client, model, frames):
    ids, x = frames
    with pytest.raises(InvalidInput) as e:
        client.stream_grpc([x[0][:5]], model=model.id, vertex_ids=ids).collect()
    assert e.value.grpc_status == "INVALID_ARGUMENT" and "12" in str(e.value)
    assert e.value.code == "marker_error"  # the REST code, from the trailing metadata
    bad = x[0].copy()
    bad[0, 0] = np.nan
    with pytest.raises(InvalidInput) as e:
        client.stream_grpc([bad], model=model.id, vertex_ids=ids).collect()
    assert e.value.grpc_status == "INVALID_ARGUMENT"
    with pytest.raises(InvalidInput):
        client.stream_grpc([x[0]], model=model.id, vertex_ids=[0, 1, 10**6]).collect()


def test_too_large_and_cancelled_job(client, built, tmp_path):
    big = tmp_path / "big.ply"
    big.write_bytes(b"ply\n" + b"\0" * (UPLOAD_LIMIT + 1000))
    with pytest.raises(TooLarge) as e:
        client.upload_dataset([big])
    assert e.value.status == 413
    job = client.build_model(built["dataset"], **BUILD, wait=False)
    client.cancel_job(job)
    with pytest.raises(JobFailed) as e:
        client.wait_job(job, timeout=120)
    assert e.value.job.state == "cancelled"


def test_unreachable_server():
    port = free_port()
    with Client(f"http://127.0.0.1:{port}", timeout=5) as c:
        with pytest.raises(Unavailable):
            c.list_models()
        with pytest.raises(Unavailable) as e:
            c.grpc.list_models()
        assert e.value.grpc_status == "UNAVAILABLE"


def test_default_grpc_target(monkeypatch):
    """The gRPC target: the argument, else $SHELLPGA_GRPC_TARGET, else the REST host on 50051."""
    monkeypatch.delenv("SHELLPGA_GRPC_TARGET", raising=False)
    assert Client("http://10.1.2.3:8000").grpc_target == "10.1.2.3:50051"
    assert Client("http://[::1]:8000").grpc_target == "[::1]:50051"
    monkeypatch.setenv("SHELLPGA_GRPC_TARGET", "grpc.example:443")
    assert Client("http://10.1.2.3:8000").grpc_target == "grpc.example:443"
    assert Client("http://10.1.2.3:8000", grpc_target="h:1").grpc_target == "h:1"


@pytest.fixture(scope="module")
def keyed(tmp_path_factory, client, model):
    """A server that requires keys, holding the session model (uploaded with the admin key)."""
    keys = ",".join(f"{k}:{scope}" for scope, k in KEYS.items())
    srv = Server(
        tmp_path_factory.mktemp("keyed") / "data", {"SHELLPGA_API_KEYS": keys}, "keyed"
    ).start()
    with Client(srv.url, KEYS["admin"], grpc_target=srv.grpc_target) as admin:
        admin.upload_model(client.download_model(model), "tubes.spga")
    yield srv
    srv.stop()


def test_api_keys(keyed, model, frames):
    ids, x = frames
    url, target = keyed.url, keyed.grpc_target
    clients = {
        name: Client(url, key, grpc_target=target)
        for name, key in {**KEYS, "none": None, "wrong": "wrong-key-0001"}.items()
    }
    try:
        for name in ("none", "wrong"):
            with pytest.raises(Unauthorized) as e:
                clients[name].list_models()
            assert e.value.status == 401
            with pytest.raises(Unauthorized) as e:
                clients[name].grpc.list_models()
            assert e.value.grpc_status == "UNAUTHENTICATED"
        read = clients["read"]
        assert [m.id for m in read.list_models()] == [model.id]
        assert [m.id for m in read.grpc.list_models()] == [model.id]
        with pytest.raises(Forbidden) as e:
            read.project(model, x[0])
        assert e.value.status == 403
        with pytest.raises(Forbidden) as e:
            read.grpc.project(model, client_mean(read, model))
        assert e.value.grpc_status == "PERMISSION_DENIED"
        with pytest.raises(Forbidden):
            read.create_fit(model, vertex_ids=ids)
        with pytest.raises(Forbidden):
            read.stream_grpc([x[0]], model=model.id, vertex_ids=ids).collect()
        fit = clients["fit"]
        session = fit.create_fit(model, vertex_ids=ids)
        with pytest.raises(Forbidden):  # the handshake refuses the read key
            read.stream_websocket(session, [x[0]]).collect()
        with pytest.raises(Unauthorized):
            clients["none"].stream_websocket(session, [x[0]]).collect()
        (one,) = fit.stream_websocket(session, [x[0]]).collect()
        assert one.frame == 0
        with pytest.raises(Forbidden):
            fit.delete_model(model)  # admin only
    finally:
        for c in clients.values():
            c.close()


def client_mean(c: Client, model) -> np.ndarray:
    return c.mean(model).vertices
