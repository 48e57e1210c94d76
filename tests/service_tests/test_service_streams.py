"""Fit streams that must not die, against a real server whose fits are slowed on purpose.

The server of this module runs with the test-only settings `SHELLPGA_TEST_FIT_DELAY_SECONDS`
(every exact fit first sleeps: each frame of an exact session, each exact fit in the worker of
a tracking session) and `SHELLPGA_TEST_FALLBACK_FRAMES` (frame 3 of every session is
replaced by the mean and flagged as a projection that fell back to it), and with a WebSocket
keepalive of 0.5 s / 1 s (uvicorn's `--ws-ping-interval`, `--ws-ping-timeout`); the client pings
as often. A server that stopped reading the socket while a frame is fitted (so that neither side's
pings are answered) fails these streams within a second or two.

Streams go through the Python client's own calls (`stream_websocket(window=...)`,
`stream_grpc`), as the defects of issue 22 were found.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from .helpers import REPO
from .test_service_fits import layout_ids, motion, new_session, ws_url

CLIENT_SRC = REPO / "clients" / "python"
if str(CLIENT_SRC) not in sys.path:
    sys.path.insert(0, str(CLIENT_SRC))

DELAY = 1.5  # seconds every fit sleeps first (more than the 1 s keepalive timeout)
FORCED = 3  # the frame index forced to fall back
PING = ("--ws-ping-interval", "0.5", "--ws-ping-timeout", "1")


@pytest.fixture(scope="module")
def slow(make_server, model_file):
    """(server, model id): the slowed server, with the session model uploaded."""
    srv = make_server(
        "slowfits",
        args=PING,
        SHELLPGA_TEST_FIT_DELAY_SECONDS=DELAY,
        SHELLPGA_TEST_FALLBACK_FRAMES=str(FORCED),
    )
    up = srv.client.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)})
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    # a first fit compiles this process's kernels (a minute on a busy machine): not in a test
    ids = layout_ids(seed=2)
    for extra in ({}, {"tracking_radius": 0.01}):
        sid = new_session(srv.client, mid, ids, **extra)["id"]
        frames = motion(2, ids, seed=2).tolist()
        r = srv.client.post(f"/v1/fits/{sid}/frames", json={"frames": frames}, timeout=600)
        assert r.status_code == 200, r.text
    return srv, mid


@pytest.fixture(scope="module")
def py_client(slow):
    from shellpga_client import Client

    srv, _ = slow
    with Client(srv.url, grpc_target=srv.grpc_target, timeout=120.0) as c:
        yield c


def check_flags(fits, forced=FORCED):
    """Frame `forced` says it fell back to the mean (and is degenerate); no other frame does."""
    for f in fits:
        if f.frame == forced:
            assert f.fallback and "mean" in f.flags, f
            assert f.degenerate and "at_mean" in f.flags, f
            assert "mean" in f.message, f.message
            assert np.all(f.alpha == 0) and f.rho == 1.0
        else:
            assert not f.fallback and "mean" not in f.flags, (f.frame, f.flags, f.message)


def test_websocket_window_with_a_slow_fit(slow, py_client):
    """An exact session: every frame's fit is slow, and the pings flow meanwhile."""
    srv, mid = slow
    ids = layout_ids(seed=3)
    session = new_session(srv.client, mid, ids)
    frames = motion(6, ids, seed=3)
    start = time.monotonic()
    fits = py_client.stream_websocket(
        session["id"], frames, window=4, ping_interval=0.5, ping_timeout=1.0, reply_timeout=300
    ).collect()
    assert [f.frame for f in fits] == list(range(6))
    assert time.monotonic() - start >= 6 * DELAY  # the fits were slow: pings had to flow
    check_flags(fits)
    assert "keepalive" not in srv.log()


def test_websocket_every_frame_in_flight(slow, py_client):
    """The whole recording at once (window 10): every frame answered, in order."""
    srv, mid = slow
    ids = layout_ids(seed=4)
    session = new_session(srv.client, mid, ids)
    frames = motion(5, ids, seed=4)
    fits = py_client.stream_websocket(
        session["id"], frames, window=10, ping_interval=0.5, ping_timeout=1.0, reply_timeout=300
    ).collect()
    assert [f.frame for f in fits] == list(range(5))
    check_flags(fits)


def test_grpc_stream_with_a_slow_fit(slow, py_client):
    srv, mid = slow
    ids = layout_ids(seed=5)
    frames = motion(5, ids, seed=5)
    stream = py_client.stream_grpc(frames, model=mid, vertex_ids=ids, gamma=1.0)
    fits = stream.collect()
    assert [f.frame for f in fits] == list(range(5))
    check_flags(fits)
    seq = srv.client.get(f"/v1/fits/{stream.session_id}/sequence").json()
    assert [f["fallback"] for f in seq["frames"]] == [k == FORCED for k in range(5)]


def test_the_stored_sequence_flags_the_fallback(slow, py_client):
    from shellpga.core import load_sequence

    srv, mid = slow
    ids = layout_ids(seed=6)
    session = new_session(srv.client, mid, ids)
    sid = session["id"]
    frames = motion(4, ids, seed=6)
    r = srv.client.post(f"/v1/fits/{sid}/frames", json={"frames": frames.tolist()})
    assert r.status_code == 200, r.text
    replies = r.json()["frames"]
    assert [f["fallback"] for f in replies] == [False, False, False, True]
    seq = srv.client.get(f"/v1/fits/{sid}/sequence").json()
    got = seq["frames"][FORCED]
    assert got["fallback"] and got["degenerate"], got
    assert {"mean", "at_mean"} <= set(got["flags"]) and "mean" in got["message"]
    assert not any(f["fallback"] or f["degenerate"] for f in seq["frames"][:FORCED])
    one = srv.client.get(f"/v1/fits/{sid}").json()
    assert one["frames"] == 4
    r = srv.client.get(f"/v1/fits/{sid}/sequence?format=npz")
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "s.npz").write_bytes(r.content)
        stored = load_sequence(Path(d) / "s.npz")
    record = stored.frame(FORCED)
    assert record.fallback and record.degenerate and "mean" in record.flags
    assert record.message == got["message"]
    assert stored.frame(0).flags == () and not stored.frame(0).fallback
    # the client's Sequence too
    s = py_client.sequence(sid)
    assert list(s.fallback) == [False, False, False, True]


def test_a_disconnect_is_logged_and_stops_the_fits(slow):
    srv, mid = slow
    ids = layout_ids(seed=7)
    session = new_session(srv.client, mid, ids)
    sid = session["id"]
    frames = motion(6, ids, seed=7)
    with connect(ws_url(srv, sid), open_timeout=30) as ws:
        for x in frames:
            ws.send(json.dumps({"markers": x.tolist()}))
        first = json.loads(ws.recv(timeout=60))
        assert first["frame"] == 0
        ws.close(code=4000, reason="client gone")
    time.sleep(3 * DELAY)
    deadline = time.monotonic() + 30
    while "client gone" not in srv.log() and time.monotonic() < deadline:
        time.sleep(0.2)
    log = srv.log()
    line = next(ln for ln in log.splitlines() if "client gone" in ln)
    assert sid in line and "4000" in line, line
    # the frame being fitted when the client left may be stored; no later one is
    n = srv.client.get(f"/v1/fits/{sid}").json()["frames"]
    assert 1 <= n <= 2, n
    time.sleep(2 * DELAY)
    assert srv.client.get(f"/v1/fits/{sid}").json()["frames"] == n


@pytest.mark.parametrize("transport", ["websocket", "grpc"])
def test_a_tracking_stream_never_waits_for_an_exact_fit(slow, py_client, transport):
    """Every exact fit sleeps first, yet after the first frame every frame is answered at once
    on the linearisation, in order; when the stream ends the exact fits of the provisional
    frames are still running. Once the session is final they have replaced those frames."""
    srv, mid = slow
    ids = layout_ids(seed=8)
    frames = motion(6, ids, seed=8)  # large steps: frames beyond the radius
    if transport == "websocket":
        sid = new_session(srv.client, mid, ids, tracking_radius=0.01)["id"]
        fits = py_client.stream_websocket(
            sid, frames, window=3, ping_interval=0.5, ping_timeout=1.0, reply_timeout=300
        ).collect()
    else:
        stream = py_client.stream_grpc(
            frames, model=mid, vertex_ids=ids, gamma=1.0, tracking_radius=0.01
        )
        fits = stream.collect()
        sid = stream.session_id
    info = py_client.get_fit(sid)
    assert [f.frame for f in fits] == list(range(6))
    assert not fits[0].tracked and all(f.tracked for f in fits[1:])
    provisional = [f.frame for f in fits if f.provisional]
    assert provisional and all("provisional" in fits[k].flags for k in provisional)
    assert not info.final and info.provisional_frames >= 1 and info.raw["refitting"] >= 1
    final = py_client.wait_fit_final(sid, timeout=300)
    assert final.final and final.provisional_frames == 0 and final.frames == 6
    seq = srv.client.get(f"/v1/fits/{sid}/sequence").json()["frames"]
    for k in provisional:
        assert not seq[k]["provisional"] and not seq[k]["tracked"], seq[k]
        assert seq[k]["refined"], seq[k]  # told apart from frames fitted exactly at once
        if k != FORCED:  # (a forced frame's first answer was the mean; its refit is not)
            assert seq[k]["marker_rms"] <= fits[k].marker_rms + 1e-9
    assert not any(f["provisional"] for f in seq)
    assert srv.client.get(f"/v1/fits/{sid}/sequence").json()["final"]
    assert list(py_client.sequence(sid).provisional) == [False] * 6
    # refitted: the provisional frames, and the forced one if its exact fit was scheduled (its
    # first answer, the forced mean, was replaced too); never a frame answered exactly at once
    refined = {k for k in range(6) if seq[k]["refined"]}
    assert set(provisional) <= refined <= set(provisional) | {FORCED}, (refined, provisional)
    assert 0 not in refined
    assert list(py_client.sequence(sid).refined) == [k in refined for k in range(6)]


def test_a_client_leaving_mid_refinement_loses_nothing(slow, py_client):
    srv, mid = slow
    ids = layout_ids(seed=9)
    sid = new_session(srv.client, mid, ids, tracking_radius=0.01)["id"]
    frames = motion(5, ids, seed=9)
    with connect(ws_url(srv, sid), open_timeout=30) as ws:
        replies = []
        for x in frames:
            ws.send(json.dumps({"markers": x.tolist()}))
            replies.append(json.loads(ws.recv(timeout=120)))
        ws.close(code=4000, reason="client gone mid refinement")
    assert any(r["provisional"] for r in replies)
    assert not py_client.get_fit(sid).final  # the refits outlive the stream
    final = py_client.wait_fit_final(sid, timeout=300)
    assert final.frames == 5 and final.provisional_frames == 0
    seq = srv.client.get(f"/v1/fits/{sid}/sequence").json()["frames"]
    assert [f["frame"] for f in seq] == list(range(5))
    assert all(not f["provisional"] for f in seq)


def test_refits_lost_when_the_server_stops_are_flagged(make_server, model_file):
    """Exact fits that sleep long are still queued when the server is killed; at the next start
    their frames keep their first answers, flagged refit_failed, and the session is final."""
    srv = make_server("lostrefits", SHELLPGA_TEST_FIT_DELAY_SECONDS=5)
    up = srv.client.post("/v1/models/upload", files={"file": ("tubes.spga", model_file)})
    assert up.status_code == 201, up.text
    ids = layout_ids(seed=10)
    sid = new_session(srv.client, up.json()["id"], ids, tracking_radius=0.01)["id"]
    frames = motion(5, ids, seed=10)
    r = srv.client.post(f"/v1/fits/{sid}/frames", json={"frames": frames.tolist()}, timeout=600)
    assert r.status_code == 200, r.text
    first = r.json()["frames"]
    provisional = [f["frame"] for f in first if f["provisional"]]
    assert provisional and not srv.client.get(f"/v1/fits/{sid}").json()["final"]
    srv.kill()
    srv.start()
    info = srv.client.get(f"/v1/fits/{sid}").json()
    assert info["final"] and info["provisional_frames"] == 0 and info["frames"] == 5, info
    seq = srv.client.get(f"/v1/fits/{sid}/sequence").json()["frames"]
    for k in provisional:
        got = seq[k]
        assert "refit_failed" in got["flags"] and got["fallback"] and not got["provisional"]
        assert "lost when the server stopped" in got["message"]
        assert got["alpha"] == first[k]["alpha"]  # the first answer, kept
    assert "flagged refit_failed" in srv.log()
