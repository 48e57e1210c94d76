"""Playback of a fit session over REST: a range of frames as one binary stream (header, one
record per frame), each frame the session's reconstruction or saying how far it may be from it,
and the range checks."""

from __future__ import annotations

import json
import struct

import numpy as np

from .helpers import assert_problem
from .test_service_fits import layout_ids, load_ply, motion, new_session


def parse_frames(body: bytes):
    """(header, frames (n,), exact (n,), error (n,), vertices (n, V, 3)) of a playback stream."""
    (n,) = struct.unpack_from("<I", body)
    header = json.loads(body[4 : 4 + n])
    V = header["vertices"]
    record = np.dtype(
        [
            ("frame", "<i4"),
            ("exact", "u1"),
            ("pad", "u1", 3),
            ("error", "<f8"),
            ("vertices", header["dtype"], (V, 3)),
        ]
    )
    assert record.itemsize == header["record_bytes"]
    recs = np.frombuffer(body[4 + n :], dtype=record)
    assert len(recs) == header["frames"]
    return header, recs["frame"], recs["exact"].astype(bool), recs["error"], recs["vertices"]


def test_frames_stream_and_its_checks(client, built, model):
    ids = layout_ids(seed=5)
    session = new_session(client, built["model_id"], ids)
    sid = session["id"]
    # small steps (the first frames of a long motion): frames between keyframes are interpolated
    frames = motion(80, ids, seed=5)[:6]
    r = client.post(f"/v1/fits/{sid}/frames", json={"frames": frames.tolist()})
    assert r.status_code == 200, r.text
    size = float(np.linalg.norm(np.ptp(model.mean, axis=0)))
    for level, tolerance in [("full", 1e-3), ("coarse", 0.0)]:
        r = client.get(
            f"/v1/fits/{sid}/frames",
            params={
                "start": 1,
                "stop": 6,
                "level": level,
                "tolerance": tolerance,
                "dtype": "float64",
            },
        )
        assert r.status_code == 200, r.text
        assert r.headers["content-type"].startswith("application/vnd.shellpga.frames")
        header, frames, exact, error, vertices = parse_frames(r.content)
        assert header["format"] == "shellpga-frames" and header["level"] == level
        assert list(frames) == [1, 2, 3, 4, 5] and r.headers["X-Shellpga-Frames"] == "5"
        assert exact[0] and exact[-1] and (tolerance > 0 or exact.all())
        assert tolerance == 0 or not exact.all()  # the interpolated branch below is exercised
        for k, x, ex, err in zip(frames, vertices, exact, error, strict=True):
            one, _ = load_ply(client.get(f"/v1/fits/{sid}/frames/{k}/mesh?level={level}").content)
            miss = float(np.linalg.norm(x - one, axis=1).max()) / size
            # the mesh endpoint's PLY is float32: 1e-6 of the size is below its rounding
            assert (err == 0 and miss < 1e-5) if ex else (err <= tolerance and miss <= err + 1e-5)
    # float32 by default, the whole sequence
    header, frames, *_ = parse_frames(client.get(f"/v1/fits/{sid}/frames").content)
    assert header["dtype"] == "<f4" and list(frames) == list(range(6))
    # the range checked before anything is sent
    for params, words in [
        ({"start": 0, "stop": 7}, "out of range"),
        ({"start": 4, "stop": 4}, "out of range"),
        ({"start": 5, "stop": 2}, "out of range"),
    ]:
        assert_problem(client.get(f"/v1/fits/{sid}/frames", params=params), 422, words)
    assert_problem(client.get(f"/v1/fits/{sid}/frames", params={"tolerance": -1}), 422)
    assert_problem(client.get(f"/v1/fits/{sid}/frames", params={"level": "fine"}), 422)
    client.delete(f"/v1/fits/{sid}")
    assert_problem(client.get(f"/v1/fits/{sid}/frames"), 404)


def test_python_client_plays_frames(server, client, built):
    from shellpga_client import Client, PlayedFrames

    ids = layout_ids(seed=6)
    sid = new_session(client, built["model_id"], ids)["id"]
    r = client.post(f"/v1/fits/{sid}/frames", json={"frames": motion(4, ids, seed=6).tolist()})
    assert r.status_code == 200, r.text
    with Client(server.url) as c:
        played = c.play_frames(sid, 1, 4, level="coarse", tolerance=0.0, dtype="float64")
    assert isinstance(played, PlayedFrames) and list(played.frames) == [1, 2, 3]
    assert played.exact.all() and not played.error.any()
    body = client.get(
        f"/v1/fits/{sid}/frames",
        params={"start": 1, "stop": 4, "level": "coarse", "tolerance": 0.0, "dtype": "float64"},
    ).content
    np.testing.assert_array_equal(played.vertices, parse_frames(body)[4])
    client.delete(f"/v1/fits/{sid}")
