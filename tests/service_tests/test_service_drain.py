"""SIGTERM during fit streams (issue 27, item 4): `shellpga serve` drains them before it closes.

Against `shellpga serve` (its own uvicorn server, as users run it) with every fit slowed on
purpose (`SHELLPGA_TEST_FIT_DELAY_SECONDS`): frames a WebSocket stream had sent before the
SIGTERM are fitted, stored and answered in order; a frame sent during the drain is answered
`shutting_down` and not stored; the stream closes with 1012; a gRPC stream's next frame is
refused UNAVAILABLE (shutting_down). After the restart the sessions hold exactly the frames their
clients were answered for.
"""

from __future__ import annotations

import json
import signal
import time

import grpc
import pytest
from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from .test_grpc import frame_request, open_request
from .test_service_fits import layout_ids, motion, new_session, ws_url

DELAY = 1.0  # seconds every exact fit sleeps first
#: How `shellpga serve` ends on SIGTERM: uvicorn re-raises the signal once it has shut down.
STOPPED = (0, -signal.SIGTERM)


@pytest.fixture(scope="module")
def draining(make_server, tube_model_file):
    """(server, model id): `shellpga serve` with slowed fits and the session's model."""
    srv = make_server(
        "drain",
        cli=True,
        SHELLPGA_TEST_FIT_DELAY_SECONDS=DELAY,
        SHELLPGA_SHUTDOWN_GRACE_SECONDS=30,  # the drain's bound: ample for three frames
    )
    up = srv.client.post("/v1/models/upload", files={"file": ("tubes.spga", tube_model_file)})
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    ids = layout_ids(seed=11)
    sid = new_session(srv.client, mid, ids)["id"]  # a first fit compiles: not in the test
    r = srv.client.post(f"/v1/fits/{sid}/frames", json={"frames": motion(1, ids).tolist()})
    assert r.status_code == 200, r.text
    return srv, mid


def _frames(srv, sid) -> int:
    return srv.client.get(f"/v1/fits/{sid}").json()["frames"]


def test_sigterm_answers_every_received_frame_then_closes_1012(draining):
    srv, mid = draining
    ids = layout_ids(seed=12)
    sid = new_session(srv.client, mid, ids)["id"]
    frames = motion(5, ids, seed=12)
    replies, closed = [], None
    with connect(ws_url(srv, sid), open_timeout=30) as ws:
        for x in frames[:4]:
            ws.send(json.dumps({"markers": x.tolist()}))
        replies.append(json.loads(ws.recv(timeout=60)))  # frame 0; frames 1-3 are queued
        srv.proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        ws.send(json.dumps({"markers": frames[4].tolist()}))  # arrives during the drain
        try:
            while True:
                replies.append(json.loads(ws.recv(timeout=60)))
        except ConnectionClosed as exc:
            closed = exc.rcvd
    assert srv.proc.wait(60) in STOPPED, srv.log()[-3000:]

    assert [r.get("frame") for r in replies[:4]] == [0, 1, 2, 3], replies
    assert [r.get("code") for r in replies[4:]] == ["shutting_down"], replies[4:]
    assert "resume" in replies[4]["error"]
    assert closed is not None and closed.code == 1012, closed
    assert "resume from the session's frame count" in closed.reason
    log = srv.log()
    assert "draining 1 fit stream" in log and f"fit stream {sid}: drained at shutdown" in log

    srv.start()  # the same data: what was answered is stored, and nothing else
    assert _frames(srv, sid) == 4


def test_sigterm_refuses_a_grpc_streams_next_frame(draining):
    srv, mid = draining
    ids = layout_ids(seed=13)
    frames = motion(4, ids, seed=13)
    sent = []

    def requests():
        yield open_request(mid, ids)
        for k, x in enumerate(frames):
            while len(sent) < k:  # one frame at a time: sent after the previous reply
                time.sleep(0.01)
            yield frame_request(x)

    with grpc.insecure_channel(srv.grpc_target) as channel:
        call = pb_grpc.ShellPGAStub(channel).FitStream(requests(), timeout=120)
        opened = next(call)
        sid = opened.session_id
        sent.append(next(call))  # frame 0 answered; frame 1 goes out now
        sent.append(next(call))  # frame 1 answered
        srv.proc.send_signal(signal.SIGTERM)
        time.sleep(1.0)  # the server drains before frame 2 goes out
        with pytest.raises(grpc.RpcError) as info:
            while True:
                sent.append(next(call))
    assert srv.proc.wait(60) in STOPPED, srv.log()[-3000:]
    err = info.value
    assert err.code() is grpc.StatusCode.UNAVAILABLE, err
    assert dict(err.trailing_metadata())["shellpga-code"] == "shutting_down"
    answered = len(sent)
    assert answered >= 2 and f"{answered} frame(s) of this stream were answered" in err.details()

    srv.start()
    assert _frames(srv, sid) == answered
