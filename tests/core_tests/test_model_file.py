"""The `.spga` model file (core.model_file): exact round trip, stable digest, damage rejected."""

from __future__ import annotations

import datetime as _dt
import json
import os
import types
import zipfile

import numpy as np
import pytest
from shellpga.core.errors import ModelFileError, ModelVersionError
from shellpga.core.model import model_file
from shellpga.core.model.model import FORMAT_VERSION, ShapeModel
from shellpga.core.model.model_file import (
    earlier_model_digest,
    load_model,
    model_digest,
    read_model_metadata,
    save_model,
)

N, M, m, K, J = 4, 30, 12, 2, 2
ARRAY_FIELDS = model_file._ARRAY_FIELDS


def make_model(seed: int = 0) -> ShapeModel:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((N, N)))
    return ShapeModel(
        faces=rng.integers(0, M, size=(56, 3)).astype(np.int64),
        coarse_faces=rng.integers(0, m, size=(20, 3)).astype(np.int64),
        kept=np.sort(rng.choice(M, size=m, replace=False)).astype(np.int64),
        energy_params={"mu": 1.0, "lam": 1.0, "eta": 1e-3},
        K=K,
        inputs=rng.standard_normal((N, M, 3)),
        weights=np.full(N, 1.0 / N),
        arms=rng.standard_normal((N, K + 1, m, 3)),
        mean=rng.standard_normal((M, 3)),
        gram=rng.standard_normal((N, N)),
        eigenvalues=np.sort(rng.random(N))[::-1].copy(),
        eigenvectors=q,
        variations_coarse=rng.standard_normal((J, m, 3)),
        reflections_coarse=rng.standard_normal((J, m, 3)),
        variations=rng.standard_normal((J, M, 3)),
        reflections=rng.standard_normal((J, M, 3)),
        prolongation={
            "data": rng.random(40),
            "indices": rng.integers(0, m, size=40).astype(np.int32),
            "indptr": np.arange(M + 1, dtype=np.int64),
            "weights32": rng.random((M, 2)).astype(np.float32),
            "mask": rng.random(M) > 0.5,
        },
        name="synthetic ünïcode",
        stats={
            "build_seconds": 1.25,
            "newton": {"iterations": [3, 4, 5], "converged": True, "residual": 1e-11},
            "notes": None,
            "nested": {"deeper": {"list": [{"a": 1}, {"b": "x"}]}},
        },
    )


def assert_same_model(a: ShapeModel, b: ShapeModel) -> None:
    for field in ARRAY_FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype, field
        assert x.shape == y.shape, field
        assert x.tobytes() == y.tobytes(), field
    assert list(a.prolongation) == list(b.prolongation)
    for key in a.prolongation:
        x, y = a.prolongation[key], b.prolongation[key]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), key
    assert a.energy_params == b.energy_params
    assert a.stats == b.stats
    assert a.K == b.K and type(a.K) is type(b.K)
    assert a.name == b.name


def rewrite(src, dst, *, meta_edit=None, arrays_edit=None, recompute_digest=True):
    """Rebuild a model file from `src` with edited metadata/arrays and valid zip and file checks."""
    meta = read_model_metadata(src)
    with np.load(src, allow_pickle=False) as npz:
        arrays = {f"{k}.npy": npz[k] for k in npz.files if k != "metadata.json"}
    if arrays_edit:
        arrays_edit(arrays)
    if meta_edit:
        meta_edit(meta)
    if recompute_digest:
        meta["content_sha256"] = model_file._content_digest(meta)
    model_file._write_container(dst, meta, arrays)


@pytest.fixture
def model():
    return make_model()


@pytest.fixture
def saved(model, tmp_path):
    path = tmp_path / "model.spga"
    digest = save_model(model, path)
    return path, digest


# --- round trip and digest ---------------------------------------------------------------------


def test_round_trip_is_exact(model, saved):
    path, _ = saved
    loaded = load_model(path)
    assert_same_model(model, loaded)
    for name in ("faces", "coarse_faces", "kept"):
        assert getattr(loaded, name).dtype == np.int64
    assert loaded.prolongation["indices"].dtype == np.int32
    assert loaded.prolongation["weights32"].dtype == np.float32
    assert loaded.prolongation["mask"].dtype == np.bool_
    assert loaded.mean.flags.writeable and loaded.mean.flags.c_contiguous
    assert loaded.J == J and loaded.n == N and loaded.coarse_vertices == m


def test_int32_faces_are_stored_as_int64(model, tmp_path):
    model.faces = model.faces.astype(np.int32)
    path = tmp_path / "m.spga"
    save_model(model, path)
    loaded = load_model(path)
    assert loaded.faces.dtype == np.int64
    assert np.array_equal(loaded.faces, model.faces)


def test_json_fields_are_normalised(model, tmp_path):
    model.stats = {"count": np.int64(3), "value": np.float64(0.5), "vec": np.arange(3), "t": (1, 2)}
    model.K = np.int64(2)
    path = tmp_path / "m.spga"
    digest = save_model(model, path)
    loaded = load_model(path)
    assert loaded.stats == {"count": 3, "value": 0.5, "vec": [0, 1, 2], "t": [1, 2]}
    assert type(loaded.stats["count"]) is int and type(loaded.K) is int
    assert model_digest(loaded) == digest == model_digest(model)


def test_file_is_npz_compatible(model, saved):
    path, _ = saved
    with np.load(path, allow_pickle=False) as npz:
        assert np.array_equal(npz["mean"], model.mean)
        assert np.array_equal(npz["prolongation/indices"], model.prolongation["indices"])


def test_digest_stable_across_saves_and_creation_times(model, tmp_path, monkeypatch):
    digests, files = [], []
    for i, year in enumerate((2001, 2031)):
        stamp = _dt.datetime(year, 1, 1, tzinfo=_dt.UTC)
        fake = types.SimpleNamespace(
            datetime=types.SimpleNamespace(now=lambda tz, stamp=stamp: stamp), UTC=_dt.UTC
        )
        monkeypatch.setattr(model_file, "_dt", fake)
        path = tmp_path / f"m{i}.spga"
        digests.append(save_model(model, path))
        files.append(path)
    monkeypatch.undo()
    assert digests[0] == digests[1] == model_digest(model)
    metas = [read_model_metadata(p) for p in files]
    assert metas[0]["created"] != metas[1]["created"]
    assert metas[0]["content_sha256"] == metas[1]["content_sha256"]  # the metadata checksum
    assert model_digest(load_model(files[0])) == digests[0]
    assert len(digests[0]) == 64 and int(digests[0], 16) >= 0


@pytest.mark.parametrize(
    "change",
    [
        lambda mo: mo.mean.__setitem__((0, 0), np.nextafter(mo.mean[0, 0], np.inf)),
        lambda mo: mo.prolongation["indices"].__setitem__(0, mo.prolongation["indices"][0] + 1),
        lambda mo: setattr(mo, "eigenvalues", mo.eigenvalues.astype(np.float32)),
        lambda mo: setattr(mo, "gram", mo.gram.reshape(2, 8)),
        lambda mo: mo.prolongation.__setitem__("extra", np.zeros(1)),
        lambda mo: setattr(mo, "name", "other"),
        lambda mo: mo.energy_params.__setitem__("eta", 2e-3),
        lambda mo: setattr(mo, "K", 3),
    ],
)
def test_digest_changes_with_content(change):
    model = make_model()
    before = model_digest(model)
    change(model)
    assert model_digest(model) != before


def test_digest_leaves_out_build_stats_which_the_checksum_covers(model, tmp_path):
    """Build timings and solver reports (`stats`) are not the model: the digest (its id) stays;
    the metadata checksum still covers them, and the digest earlier releases gave it did."""
    before, earlier = model_digest(model), earlier_model_digest(model)
    assert save_model(model, tmp_path / "a.spga") == before
    first = read_model_metadata(tmp_path / "a.spga")
    model.stats["seconds"] = 123.0
    model.stats["newton"]["converged"] = False
    assert model_digest(model) == before
    assert earlier_model_digest(model) != earlier
    assert save_model(model, tmp_path / "b.spga") == before
    second = read_model_metadata(tmp_path / "b.spga")
    assert first["content_sha256"] != second["content_sha256"]


def test_metadata(model, saved):
    path, digest = saved
    meta = read_model_metadata(path)
    assert meta["format"] == "shellpga-model"
    assert meta["format_version"] == FORMAT_VERSION
    assert isinstance(meta["shellpga_version"], str) and meta["shellpga_version"]
    created = _dt.datetime.fromisoformat(meta["created"])
    assert created.utcoffset() == _dt.timedelta(0)
    assert meta["name"] == model.name and meta["K"] == K
    assert meta["energy_params"] == model.energy_params and meta["stats"] == model.stats
    # the metadata checksum: the digest's fields and the stats (earlier releases' digest)
    assert meta["content_sha256"] == earlier_model_digest(model) != digest
    assert meta["arrays"]["mean.npy"]["shape"] == [M, 3]
    assert meta["arrays"]["mean.npy"]["dtype"] == "<f8"
    assert meta["arrays"]["prolongation/indices.npy"]["key"] == "indices"
    assert set(meta["arrays"]) == {f"{f}.npy" for f in ARRAY_FIELDS} | {
        f"prolongation/{k}.npy" for k in model.prolongation
    }


# --- damage ------------------------------------------------------------------------------------


def test_truncated_file_rejected(saved, tmp_path):
    path, _ = saved
    data = path.read_bytes()
    cut = tmp_path / "cut.spga"
    for length in (4, 30, 200, len(data) // 3, len(data) // 2, len(data) - 100, len(data) - 64):
        cut.write_bytes(data[:length])
        with pytest.raises(ModelFileError, match="truncated or corrupted"):
            load_model(cut)
    for length in (len(data) - 30, len(data) - 1):
        cut.write_bytes(data[:length])
        with pytest.raises(ModelFileError):
            load_model(cut)
    cut.write_bytes(b"")
    with pytest.raises(ModelFileError):
        load_model(cut)


def test_flipped_byte_anywhere_rejected(model, saved, tmp_path):
    path, _ = saved
    data = path.read_bytes()
    mean_at = data.find(model.mean.tobytes())
    meta_at = data.find(b'"format_version"')
    assert mean_at > 0 and meta_at > 0
    targeted = [0, 3, mean_at, mean_at + 100, meta_at + 5, meta_at + 18, len(data) - 1]
    positions = sorted({*targeted, *range(1, len(data), 37), *range(len(data) - 200, len(data))})
    bad = tmp_path / "bad.spga"
    for pos in positions:
        flipped = bytearray(data)
        flipped[pos] ^= 0x01
        bad.write_bytes(bytes(flipped))
        with pytest.raises(ModelFileError):
            load_model(bad)
    flipped = bytearray(data)
    flipped[mean_at + 100] ^= 0x40
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ModelFileError, match="mean.npy"):
        load_model(bad)


def test_array_checksum_mismatch_names_entry(saved, tmp_path):
    path, _ = saved
    bad = tmp_path / "bad.spga"

    def edit(arrays):
        arrays["mean.npy"] = arrays["mean.npy"].copy()
        arrays["mean.npy"][3, 1] += 1.0

    # Zip CRC and file checksum valid, metadata untouched: only the array checksum can tell.
    rewrite(path, bad, arrays_edit=edit, recompute_digest=False)
    with pytest.raises(ModelFileError, match=r"checksum mismatch in entry 'mean\.npy'"):
        load_model(bad)


def test_metadata_checksum_mismatch(saved, tmp_path):
    path, _ = saved
    bad = tmp_path / "bad.spga"
    rewrite(path, bad, meta_edit=lambda meta: meta.update(K=5), recompute_digest=False)
    with pytest.raises(ModelFileError, match=r"checksum mismatch in entry 'metadata\.json'"):
        load_model(bad)
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        read_model_metadata(bad)


@pytest.mark.parametrize("version", [FORMAT_VERSION + 1, FORMAT_VERSION - 1])
def test_other_format_version_rejected(saved, tmp_path, version):
    path, _ = saved
    other = tmp_path / "other.spga"
    rewrite(path, other, meta_edit=lambda meta: meta.update(format_version=version))
    for reader in (load_model, read_model_metadata):
        with pytest.raises(ModelVersionError) as info:
            reader(other)
        message = str(info.value)
        assert f"format version {version}" in message
        assert f"reads format version {FORMAT_VERSION}" in message
        assert str(other) in message
    assert issubclass(ModelVersionError, ModelFileError)


def test_rewrite_helper_yields_a_valid_file(model, saved, tmp_path):
    # The checks above are meaningful only if an unedited rewrite loads.
    path, digest = saved
    copy = tmp_path / "copy.spga"
    rewrite(path, copy)
    assert_same_model(model, load_model(copy))
    assert model_digest(load_model(copy)) == digest


def test_missing_and_unexpected_entries_rejected(saved, tmp_path):
    path, _ = saved
    bad = tmp_path / "bad.spga"
    rewrite(path, bad, arrays_edit=lambda arrays: arrays.pop("mean.npy"))
    with pytest.raises(ModelFileError, match=r"missing entry 'mean\.npy'"):
        load_model(bad)

    def drop_everywhere(meta):
        del meta["arrays"]["gram.npy"]

    rewrite(path, bad, meta_edit=drop_everywhere, arrays_edit=lambda a: a.pop("gram.npy"))
    with pytest.raises(ModelFileError, match="missing arrays.*gram"):
        load_model(bad)
    rewrite(path, bad, arrays_edit=lambda arrays: arrays.update({"stowaway.npy": np.zeros(2)}))
    with pytest.raises(ModelFileError, match="unexpected entries"):
        load_model(bad)


def test_not_a_model_rejected(tmp_path):
    rng = np.random.default_rng(1)
    junk = tmp_path / "junk.spga"
    junk.write_bytes(rng.bytes(5000))
    with pytest.raises(ModelFileError, match="not a zip"):
        load_model(junk)
    with pytest.raises(ModelFileError, match="not a zip"):
        read_model_metadata(junk)

    unrelated = tmp_path / "unrelated.zip"
    with zipfile.ZipFile(unrelated, "w") as zf:
        zf.writestr("readme.txt", "hello")
    with pytest.raises(ModelFileError, match="not a shellpga model"):
        load_model(unrelated)

    other_json = tmp_path / "other.zip"
    with zipfile.ZipFile(other_json, "w") as zf:
        zf.writestr("metadata.json", json.dumps({"format": "something-else", "format_version": 1}))
    with pytest.raises(ModelFileError, match="not a shellpga model"):
        load_model(other_json)

    npz = tmp_path / "arrays.npz"
    np.savez(npz, a=np.zeros(3))
    with pytest.raises(ModelFileError, match="not a shellpga model"):
        load_model(npz)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "absent.spga")


# --- writing: atomicity and refusals -----------------------------------------------------------


def test_save_leaves_no_temporary_files(model, tmp_path):
    path = tmp_path / "m.spga"
    save_model(model, path)
    save_model(model, path)  # overwrite
    assert os.listdir(tmp_path) == ["m.spga"]
    assert (path.stat().st_mode & 0o777) == 0o644


def test_failed_save_keeps_existing_file(model, tmp_path, monkeypatch):
    path = tmp_path / "m.spga"
    save_model(model, path)
    before = path.read_bytes()
    other = make_model(seed=7)

    calls = {"n": 0}
    real_write = np.lib.format.write_array

    def failing_write(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("disk on fire")
        return real_write(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", failing_write)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save_model(other, path)
    monkeypatch.undo()

    def failing_replace(src, dst):
        raise OSError("replace failed")

    monkeypatch.setattr(model_file.os, "replace", failing_replace)
    with pytest.raises(OSError, match="replace failed"):
        save_model(other, path)
    monkeypatch.undo()

    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.spga"]
    assert_same_model(model, load_model(path))


def test_a_full_disk_keeps_the_existing_model_file(model, tmp_path, disk_full):
    """ENOSPC part-way through the zip: StorageFullError, the old file intact and loadable, no
    temporary file left."""
    from shellpga.core.errors import StorageFullError

    path = tmp_path / "m.spga"
    save_model(model, path)
    before = path.read_bytes()
    with disk_full(tmp_path, room=len(before) // 2):
        with pytest.raises(StorageFullError, match="m.spga"):
            save_model(make_model(seed=7), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.spga"]
    assert_same_model(model, load_model(path))


def test_save_into_missing_directory(model, tmp_path):
    with pytest.raises(FileNotFoundError):
        save_model(model, tmp_path / "nowhere" / "m.spga")
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes anywhere")
def test_save_into_readonly_directory(model, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(PermissionError):
            save_model(model, ro / "m.spga")
        assert os.listdir(ro) == []
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize(
    "spoil, match",
    [
        (lambda mo: mo.prolongation.__setitem__("../evil", np.zeros(1)), "plain name"),
        (lambda mo: mo.prolongation.__setitem__("", np.zeros(1)), "plain name"),
        (lambda mo: mo.prolongation.__setitem__("obj", np.array([{}], dtype=object)), "dtype"),
        (lambda mo: setattr(mo, "mean", np.array(["a", "b"])), "dtype"),
        (lambda mo: setattr(mo, "faces", mo.faces.astype(float)), "not integer"),
        (lambda mo: mo.stats.__setitem__("fn", print), "JSON"),
        (lambda mo: setattr(mo, "K", 2.0), "K must be an integer"),
    ],
)
def test_unstorable_model_refused(tmp_path, spoil, match):
    model = make_model()
    spoil(model)
    with pytest.raises(ModelFileError, match=match):
        save_model(model, tmp_path / "m.spga")
    assert os.listdir(tmp_path) == []
