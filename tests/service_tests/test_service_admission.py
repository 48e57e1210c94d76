"""The admission of solves (`service/admission.py`, issue 27 item 3): past `running` solves and
`waiting` queued ones a request is refused at once with 503 overloaded and Retry-After, over REST
and gRPC, and the server goes on serving; the queue's bookkeeping survives failing solves."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest
from shellpga.api.grpc_stubs import shellpga_pb2 as pb
from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc
from shellpga.service.admission import SolveAdmission
from shellpga.service.errors import Overloaded
from shellpga_client import Client
from shellpga_client import Overloaded as ClientOverloaded

from .helpers import assert_problem

#: How long every admitted solve holds its slot on the test server (SHELLPGA_TEST_SOLVE_DELAY_SECONDS).
HOLD = 3.0


def _hold(admission: SolveAdmission, started: threading.Event, release: threading.Event):
    with admission.admit("a held solve"):
        started.set()
        release.wait(10)


def test_admission_refuses_past_running_and_waiting():
    admission = SolveAdmission(running=1, waiting=1)
    release = threading.Event()
    started = [threading.Event(), threading.Event()]
    threads = [
        threading.Thread(target=_hold, args=(admission, started[i], release)) for i in range(2)
    ]
    threads[0].start()
    assert started[0].wait(5)
    threads[1].start()  # waits for the slot
    deadline = time.monotonic() + 5
    while admission.admitted < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert admission.admitted == 2 and not started[1].is_set()
    with pytest.raises(Overloaded) as info, admission.admit("the third"):
        pass
    assert "the third was not started" in str(info.value)
    assert int(info.value.headers["Retry-After"]) >= 1 and admission.refused == 1
    release.set()
    for t in threads:
        t.join(10)
    assert started[1].is_set() and admission.admitted == 0
    # a solve that raises frees its place
    with pytest.raises(ValueError), admission.admit("a failing solve"):
        raise ValueError("the solve failed")
    assert admission.admitted == 0
    with admission.admit("the next"):
        assert admission.admitted == 1


def test_retry_after_grows_with_the_queue_ahead():
    admission = SolveAdmission(running=2, waiting=10)
    admission._mean_seconds = 4.0
    admission._admitted = 2  # both slots taken: one solve's wait, over the two slots
    assert admission.retry_after() == 2
    admission._admitted = 6  # four more ahead
    assert admission.retry_after() == 10


@pytest.fixture(scope="module")
def busy(make_server, tube_model_file):
    """A server with one solve slot and one queue place, every solve held `HOLD` seconds, and the
    session's model uploaded."""
    srv = make_server(
        "busy",
        SHELLPGA_MAX_RUNNING_SOLVES=1,
        SHELLPGA_MAX_WAITING_SOLVES=1,
        SHELLPGA_TEST_SOLVE_DELAY_SECONDS=HOLD,
    )
    r = srv.client.post("/v1/models/upload", files={"file": ("tubes.spga", tube_model_file)})
    assert r.status_code in (200, 201), r.text
    return srv, r.json()["id"]


def _reconstruct(srv, model_id: str):
    return srv.client.post(
        f"/v1/models/{model_id}/reconstruct",
        params={"format": "json"},
        json={"alpha": [0.0] * 4, "rho": 1.0},
    )


def test_a_full_queue_is_answered_503_with_retry_after(busy):
    srv, model_id = busy
    with ThreadPoolExecutor(2) as pool:
        held = [pool.submit(_reconstruct, srv, model_id)]
        time.sleep(0.5)  # the first holds the slot
        held.append(pool.submit(_reconstruct, srv, model_id))
        time.sleep(0.5)  # the second waits for it
        t0 = time.monotonic()
        refused = _reconstruct(srv, model_id)
        refused_after = time.monotonic() - t0
        body = assert_problem(refused, 503, "at capacity", "retry in", code="overloaded")
        assert int(refused.headers["Retry-After"]) >= 1, refused.headers
        assert "SHELLPGA_MAX_WAITING_SOLVES" in body["detail"]
        # refused at once, not after queueing behind the held solves
        assert refused_after < HOLD, refused_after

        # gRPC: UNAVAILABLE (which gRPC clients retry), REST's code and Retry-After as metadata
        with grpc.insecure_channel(srv.grpc_target) as channel:
            stub = pb_grpc.ShellPGAStub(channel)
            with pytest.raises(grpc.RpcError) as info:
                stub.Reconstruct(
                    pb.ReconstructRequest(model_id=model_id, alpha=[0.0] * 4, rho=1.0), timeout=30
                )
        assert info.value.code() is grpc.StatusCode.UNAVAILABLE, info.value
        trailing = dict(info.value.trailing_metadata())
        assert trailing["shellpga-code"] == "overloaded" and int(trailing["retry-after"]) >= 1

        assert [f.result().status_code for f in held] == [200, 200]
    # the queue drained: served again
    assert _reconstruct(srv, model_id).status_code == 200
    assert srv.alive()


def test_the_python_client_waits_and_retries_or_raises_overloaded(busy):
    srv, model_id = busy
    with ThreadPoolExecutor(2) as pool:
        held = [pool.submit(_reconstruct, srv, model_id) for _ in range(2)]
        time.sleep(1.0)  # one solve running, one waiting: the queue is full
        with Client(srv.url, overload_retries=0) as impatient:
            with pytest.raises(ClientOverloaded) as info:
                impatient.reconstruct(model_id, [0.0] * 4)
        assert info.value.status == 503 and info.value.retry_after >= 1
        with Client(srv.url) as patient:  # retried after Retry-After until a place is free
            mesh = patient.reconstruct(model_id, [0.0] * 4)
        assert mesh.vertices.shape[1] == 3
        assert [f.result().status_code for f in held] == [200, 200]


def test_the_openapi_documents_the_overload(busy):
    srv, _ = busy
    paths = srv.client.get("/openapi.json").json()["paths"]
    for path, method in (
        ("/v1/models/{model_id}/project", "post"),
        ("/v1/models/{model_id}/reconstruct", "post"),
        ("/v1/models/{model_id}/edit", "post"),
        ("/v1/models/{model_id}/variations/{j}", "get"),
    ):
        assert "503" in paths[path][method]["responses"], path
