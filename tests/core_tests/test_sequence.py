"""FittedSequence: growing it, its JSON form, and the .npz sequence file (exact, atomic, checked)."""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest
from shellpga.core import (
    FittedSequence,
    MarkerLayout,
    SequenceError,
    SequenceFileError,
    SequenceVersionError,
    load_sequence,
    save_sequence,
)
from shellpga.core.io.zip_container import array_sha256
from shellpga.core.use import sequence as sequence_module

J = 3


def rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rigid(rng) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation(rng)
    m[:3, 3] = rng.normal(size=3)
    return m


def empty(**kw) -> FittedSequence:
    layout = MarkerLayout.from_barycentric(
        [2, 7], [[0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3]], ["A", "B"]
    )
    args = {
        "model_id": "f" * 64,
        "model_name": "horse",
        "layout": layout,
        "gamma": 0.1,
        "resolution": "coarse",
        "options": {"max_rounds": 8, "tol": 1e-6, "levels": ("coarse",), "n": np.int64(3)},
    }
    return FittedSequence(**(args | kw))


def grown(frames: int = 7, seed: int = 0) -> FittedSequence:
    rng = np.random.default_rng(seed)
    seq = empty()
    for _ in range(frames):
        seq.append(
            rng.normal(size=2 * J),
            rng.uniform(0.5, 1.5),
            rigid(rng),
            rng.uniform(0, 0.01),
            rng.uniform(0, 1),
            rng.uniform(0, 2),
        )
    return seq


def assert_same(a: FittedSequence, b: FittedSequence) -> None:
    for name in ("model_id", "model_name", "gamma", "resolution", "options", "layout"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("alpha", "rho", "rigid", "marker_rms", "fit_residual", "seconds"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == np.float64 and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # bit for bit


# --- in memory -----------------------------------------------------------------------------------


def test_empty_sequence():
    seq = empty()
    assert seq.frames == len(seq) == 0 and seq.J is None
    assert seq.alpha.shape == (0, 0) and seq.rigid.shape == (0, 4, 4) and seq.rho.shape == (0,)
    assert seq.options == {"max_rounds": 8, "tol": 1e-6, "levels": ["coarse"], "n": 3}  # as JSON
    assert seq.to_json()["frames"] == [] and seq.to_json()["J"] is None
    with pytest.raises(IndexError, match="frame 0 is out of range .*0 frames"):
        seq.frame(0)


def test_append_and_frames():
    rng = np.random.default_rng(3)
    seq = empty()
    rows = []
    for k in range(40):  # past several capacity doublings
        row = (rng.normal(size=2 * J), float(k), rigid(rng), 0.01 * k, 1.0 / (k + 1), 0.5)
        assert seq.append(*row) == k
        rows.append(row)
    assert seq.frames == 40 and seq.J == J and seq.alpha.shape == (40, 2 * J)
    np.testing.assert_array_equal(seq.alpha, np.stack([r[0] for r in rows]))
    np.testing.assert_array_equal(seq.rigid, np.stack([r[2] for r in rows]))
    np.testing.assert_array_equal(seq.rho, np.arange(40.0))
    rec = seq.frame(17)
    assert rec.frame == 17 and rec.rho == 17.0 and rec.marker_rms == 0.17
    np.testing.assert_array_equal(rec.alpha, rows[17][0])
    np.testing.assert_array_equal(rec.rigid, rows[17][2])
    rec.alpha[:] = 0  # a copy
    assert seq.alpha[17, 0] == rows[17][0][0]
    # Replacing an array from outside is seen by the next append.
    seq.rho = seq.rho * 2
    seq.append(rows[0][0], 99.0, rows[0][2], 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(seq.rho, np.r_[np.arange(40.0) * 2, 99.0])


def test_to_json():
    seq = grown(3)
    out = seq.to_json()
    assert json.loads(json.dumps(out)) == out  # plain JSON
    assert out["model_id"] == "f" * 64 and out["model_name"] == "horse" and out["J"] == J
    assert out["layout"] == seq.layout.to_json() and out["gamma"] == 0.1
    assert [f["frame"] for f in out["frames"]] == [0, 1, 2]
    f1 = out["frames"][1]
    assert set(f1) == {
        "frame",
        "alpha",
        "rho",
        "rigid",
        "marker_rms",
        "fit_residual",
        "seconds",
        "fallback",
        "degenerate",
        "provisional",
        "tracked",
        "flags",
        "message",
    }
    assert f1["alpha"] == seq.alpha[1].tolist() and f1["rigid"] == seq.rigid[1].tolist()
    assert f1["marker_rms"] == seq.marker_rms[1] and f1["seconds"] == seq.seconds[1]
    assert f1["flags"] == [] and f1["message"] == "" and not f1["fallback"]


def test_frame_flags_round_trip(tmp_path):
    """A frame that fell back (or is degenerate) says so, in memory and in the file."""
    from shellpga.core.use.sequence import DEGENERATE_FLAGS, FALLBACK_FLAGS

    seq = grown(2)
    row = seq.frame(1)
    k = seq.append(
        row.alpha, 1.0, row.rigid, 0.5, 0.9, 1.0, ("mean", "at_mean"), "fell back to the mean"
    )
    assert "mean" in FALLBACK_FLAGS and "at_mean" in DEGENERATE_FLAGS
    r = seq.frame(k)
    assert r.flags == ("mean", "at_mean") and r.fallback and r.degenerate
    assert not seq.frame(0).fallback and seq.frame(0).flags == ()
    save_sequence(seq, tmp_path / "s.npz")
    back = load_sequence(tmp_path / "s.npz")
    assert back.flags == seq.flags and back.messages == seq.messages
    assert back.frame(k).message == "fell back to the mean"
    with pytest.raises(SequenceError, match="flags"):
        seq.append(row.alpha, 1.0, row.rigid, 0.5, 0.9, 1.0, "mean")
    assert seq.frames == k + 1  # left as it was


def test_how_each_frame_was_fitted_round_trips(tmp_path):
    """A tracked frame, a provisional one (a first answer to be replaced) and exact ones."""
    from shellpga.core.use.sequence import PROVISIONAL_FLAGS

    seq = grown(2)
    row = seq.frame(1)
    seq.append(row.alpha, 1.0, row.rigid, 0.1, 0.2, 0.01, (), "", tracked=True)
    seq.append(row.alpha, 1.0, row.rigid, 0.1, 0.2, 0.01, ("provisional",), "far", tracked=True)
    assert "provisional" in PROVISIONAL_FLAGS
    assert seq.tracked == [False, False, True, True]
    assert seq.frame(3).provisional and not seq.frame(3).fallback and not seq.frame(2).provisional
    save_sequence(seq, tmp_path / "s.npz")
    back = load_sequence(tmp_path / "s.npz")
    assert back.tracked == seq.tracked and back.frame(3).to_json()["provisional"]
    with pytest.raises(SequenceError, match="tracked"):
        FittedSequence(**{**_fields(seq), "tracked": [True]})


def _fields(seq: FittedSequence) -> dict:
    names = ("model_id", "model_name", "layout", "gamma", "resolution", "options")
    per_frame = ("alpha", "rho", "rigid", "marker_rms", "fit_residual", "seconds")
    return {n: getattr(seq, n) for n in names + per_frame}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"alpha": np.zeros(2 * J + 2)}, "frame 3: alpha has 8 entries, the sequence has 2J = 6"),
        ({"alpha": np.zeros((2, 3))}, "frame 3: alpha must be a (2J,) vector"),
        ({"alpha": np.full(2 * J, np.nan)}, "frame 3: alpha is not finite"),
        ({"rho": [1.0, 2.0]}, "frame 3: rho must be a number, got shape (2,)"),
        ({"rho": np.inf}, "frame 3: rho is not finite"),
        ({"rigid": np.eye(3)}, "frame 3: rigid must be shape (4, 4)"),
        ({"rigid": 2 * np.eye(4)}, "frame 3: rigid is not a rigid motion (last row"),
        ({"rigid": np.diag([2.0, 1, 1, 1])}, "rotation block is not orthonormal"),
        ({"rigid": np.diag([-1.0, 1, 1, 1])}, "rotation block is a reflection"),
        ({"marker_rms": -0.1}, "frame 3: marker_rms is negative"),
        ({"seconds": -1.0}, "frame 3: seconds is negative"),
        ({"fit_residual": "abc"}, "frame 3: fit_residual must be numeric"),
    ],
)
def test_append_rejects_bad_frames(change, message):
    seq = grown(3)
    before = {k: getattr(seq, k).copy() for k in ("alpha", "rho", "rigid")}
    row = {"alpha": np.zeros(2 * J), "rho": 1.0, "rigid": np.eye(4), "marker_rms": 0.0}
    row |= {"fit_residual": 0.0, "seconds": 0.0}
    with pytest.raises(SequenceError) as info:
        seq.append(**(row | change))
    assert message in str(info.value)
    assert seq.frames == 3 and all(np.array_equal(getattr(seq, k), v) for k, v in before.items())


def test_first_frame_fixes_j():
    seq = empty()
    with pytest.raises(SequenceError, match="alpha must be a .2J,. vector"):
        seq.append(np.zeros(3), 1.0, np.eye(4), 0, 0, 0)
    seq.append(np.zeros(4), 1.0, np.eye(4), 0, 0, 0)
    assert seq.J == 2
    with pytest.raises(SequenceError, match="2J = 4"):
        seq.append(np.zeros(6), 1.0, np.eye(4), 0, 0, 0)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"model_id": ""}, "model_id must be a non-empty string"),
        ({"model_id": 7}, "model_id must be a non-empty string"),
        ({"layout": {"vertex_ids": [1]}}, "layout must be a MarkerLayout"),
        ({"gamma": -1.0}, "gamma must be finite and >= 0"),
        ({"gamma": float("nan")}, "gamma must be finite"),
        ({"gamma": "0.1"}, "gamma must be a number"),
        ({"resolution": "fine"}, "resolution must be one of 'coarse', 'full'"),
        ({"options": {"f": object()}}, "options are not JSON-serialisable"),
        ({"options": {"tol": float("nan")}}, "options are not JSON-serialisable"),
        ({"alpha": np.zeros((2, 3))}, "2J >= 2"),
        ({"alpha": np.zeros((2, 4)), "rho": np.zeros(3)}, "rho must have shape (2)"),
        (
            {"alpha": np.zeros((1, 4)), "rigid": np.zeros((1, 4, 4))},
            "frame 0: rigid is not a rigid",
        ),
    ],
)
def test_bad_sequences_are_rejected(kw, message):
    with pytest.raises(SequenceError) as info:
        empty(**kw)
    assert message in str(info.value)


# --- the file ------------------------------------------------------------------------------------


def test_file_round_trip_is_exact(tmp_path):
    seq = grown(25, seed=1)
    path = tmp_path / "walk.npz"
    save_sequence(seq, path)
    back = load_sequence(path)
    assert_same(seq, back)
    assert back.to_json() == seq.to_json()
    # Growing a loaded sequence works, and a re-save replaces the file atomically.
    rng = np.random.default_rng(9)
    back.append(rng.normal(size=2 * J), 1.0, rigid(rng), 0.0, 0.0, 0.1)
    save_sequence(back, path)
    assert load_sequence(path).frames == 26
    assert [p.name for p in tmp_path.iterdir()] == ["walk.npz"]  # no temporary left behind
    # numpy reads it as an .npz, without pickle.
    with np.load(path, allow_pickle=False) as npz:
        assert set(npz.files) == {
            "metadata",
            "alpha",
            "rho",
            "rigid",
            "marker_rms",
            "fit_residual",
            "seconds",
        }
        assert npz["metadata"].dtype == np.uint8
        meta = json.loads(npz["metadata"].tobytes())
        assert meta["format"] == "shellpga-sequence" and meta["format_version"] == 1
        assert meta["frames"] == 26 and meta["width"] == 2 * J
        np.testing.assert_array_equal(npz["alpha"][:25], seq.alpha)


def test_empty_sequence_file(tmp_path):
    path = tmp_path / "empty.npz"
    save_sequence(empty(), path)
    back = load_sequence(path)
    assert back.frames == 0 and back.J is None and back.alpha.shape == (0, 0)
    assert_same(empty(), back)
    back.append(np.ones(4), 1.0, np.eye(4), 0.0, 0.0, 0.0)
    assert back.J == 2


def test_vertex_layout_and_full_resolution_survive(tmp_path):
    layout = MarkerLayout.from_vertex_ids([4, 0, 9])
    seq = empty(layout=layout, resolution="full", gamma=0, options={})
    save_sequence(seq, tmp_path / "s.npz")
    back = load_sequence(tmp_path / "s.npz")
    assert back.layout.kind == "vertex" and back.layout == layout and back.gamma == 0.0
    assert back.resolution == "full"


def test_truncated_files_are_rejected(tmp_path):
    path = tmp_path / "walk.npz"
    save_sequence(grown(10), path)
    data = path.read_bytes()
    for size in (0, 3, 100, len(data) // 2, len(data) - 30, len(data) - 1):
        cut = tmp_path / f"cut{size}.npz"
        cut.write_bytes(data[:size])
        with pytest.raises(SequenceFileError, match=f"cut{size}.npz: "):
            load_sequence(cut)


def test_corrupted_files_are_rejected(tmp_path):
    path = tmp_path / "walk.npz"
    save_sequence(grown(10), path)
    data = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("alpha.npy")
    # One flipped bit inside alpha's data: the zip CRC (or the checksum behind it) sees it.
    bad = bytearray(data)
    bad[info.header_offset + 30 + len("alpha.npy") + 128 + 8] ^= 0x10
    (tmp_path / "flip.npz").write_bytes(bytes(bad))
    with pytest.raises(SequenceFileError, match="flip.npz: .*alpha.npy"):
        load_sequence(tmp_path / "flip.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(SequenceFileError, match="not a shellpga sequence file .not a zip"):
        load_sequence(tmp_path / "text.npz")
    np.savez(tmp_path / "other.npz", alpha=np.zeros((2, 2)))
    with pytest.raises(SequenceFileError, match="not a shellpga sequence file .no metadata"):
        load_sequence(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError):
        load_sequence(tmp_path / "absent.npz")


def rewrite(path, out, edit_meta=None, edit_arrays=None):
    """Copy a sequence file with its metadata (a dict) and arrays edited."""
    with np.load(path, allow_pickle=False) as npz:
        meta = json.loads(npz["metadata"].tobytes())
        arrays = {k: npz[k] for k in npz.files if k != "metadata"}
    if edit_meta:
        edit_meta(meta)
    if edit_arrays:
        edit_arrays(arrays)
    raw = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(out, metadata=raw, **arrays)
    return out


def test_version_mismatch_is_rejected(tmp_path, monkeypatch):
    path = tmp_path / "walk.npz"
    seq = grown(4)
    monkeypatch.setattr(sequence_module, "SEQUENCE_FORMAT_VERSION", 2)
    save_sequence(seq, path)
    monkeypatch.undo()
    with pytest.raises(
        SequenceVersionError, match="format version 2 .written by a newer shellpga.*reads version 1"
    ):
        load_sequence(path)
    old = rewrite(path, tmp_path / "old.npz", lambda m: m.update(format_version=0))
    with pytest.raises(SequenceVersionError, match="written by an older shellpga"):
        load_sequence(old)
    odd = rewrite(path, tmp_path / "odd.npz", lambda m: m.update(format_version="1"))
    with pytest.raises(SequenceFileError, match="format_version is '1', not an integer"):
        load_sequence(odd)


def test_inconsistent_contents_are_rejected(tmp_path):
    path = tmp_path / "walk.npz"
    save_sequence(grown(4), path)

    # An entry that disagrees with the metadata's shape, a changed value (checksum), NaN.
    def shorter(a):
        a["rho"] = a["rho"][:3]

    def changed(a):
        a["rho"] = a["rho"] + 1.0

    def lacks(m):
        del m["layout"]

    with pytest.raises(SequenceFileError, match="entry 'rho.npy' holds <f8 \\[3\\], metadata says"):
        load_sequence(rewrite(path, tmp_path / "a.npz", edit_arrays=shorter))
    with pytest.raises(SequenceFileError, match="checksum mismatch in entry 'rho.npy'"):
        load_sequence(rewrite(path, tmp_path / "b.npz", edit_arrays=changed))
    with pytest.raises(SequenceFileError, match="metadata lacks layout"):
        load_sequence(rewrite(path, tmp_path / "c.npz", lacks))

    def nan_with_checksum(m, a):
        a["seconds"] = a["seconds"].copy()
        a["seconds"][2] = np.nan
        m["arrays"]["seconds.npy"]["sha256"] = array_sha256(a["seconds"])

    holder = {}
    out = rewrite(
        path,
        tmp_path / "d.npz",
        lambda m: holder.update(meta=m),
        lambda a: nan_with_checksum(holder["meta"], a),
    )
    with pytest.raises(SequenceFileError, match="d.npz: frame 2: seconds is not finite"):
        load_sequence(out)
    bad_layout = rewrite(path, tmp_path / "e.npz", lambda m: m.update(layout={"vertex_ids": []}))
    with pytest.raises(SequenceFileError, match="e.npz: marker layout is empty"):
        load_sequence(bad_layout)
    extra = rewrite(path, tmp_path / "f.npz", edit_arrays=lambda a: a.update(junk=np.zeros(1)))
    with pytest.raises(SequenceFileError, match=r"unexpected entries \['junk.npy'\]"):
        load_sequence(extra)
    obj = tmp_path / "g.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(obj, "w") as zout:
        for name in zin.namelist():
            if name == "rho.npy":
                import io

                buf = io.BytesIO()
                np.lib.format.write_array(
                    buf, np.array([None] * 4, dtype=object), allow_pickle=True
                )
                zout.writestr(name, buf.getvalue())
            else:
                zout.writestr(name, zin.read(name))
    with pytest.raises(SequenceFileError, match="unsupported dtype object"):
        load_sequence(obj)  # never unpickled


def test_failed_save_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "walk.npz"
    save_sequence(grown(3), path)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(sequence_module.os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        save_sequence(grown(5), path)
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["walk.npz"]
    assert load_sequence(path).frames == 3


def test_a_full_disk_keeps_the_old_sequence_file(tmp_path, disk_full):
    """ENOSPC part-way through the file: StorageFullError, the old file intact, nothing left."""
    from shellpga.core.errors import StorageFullError

    path = tmp_path / "walk.npz"
    save_sequence(grown(3), path)
    before = path.read_bytes()
    with disk_full(tmp_path, room=len(before) // 2):
        with pytest.raises(StorageFullError, match="walk.npz"):
            save_sequence(grown(7), path)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["walk.npz"]
    assert load_sequence(path).frames == 3
