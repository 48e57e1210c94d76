"""Reading marker frames: .npy and .csv round trips, the CMU C3D recordings, and every bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_data
from shellpga.core import MarkerFileError, MarkerFrames, load_marker_frames
from shellpga.core.errors import MarkerError

CMU = "cmu-mocap-c3d"


def cmu(name: str):
    return require_data(f"{CMU}/{name}.c3d")


@pytest.fixture(scope="module")
def frames():
    """(5 frames, 4 markers, 3) with two missing samples."""
    x = np.random.default_rng(0).normal(size=(5, 4, 3))
    x[1, 2] = np.nan
    x[4, 0] = np.nan
    return x


# --- .npy ----------------------------------------------------------------------------------------


def test_npy_round_trip(frames, tmp_path):
    path = tmp_path / "frames.npy"
    np.save(path, frames)
    m = load_marker_frames(path)
    assert isinstance(m, MarkerFrames)
    np.testing.assert_array_equal(m.positions, frames)  # NaN where missing, bit for bit elsewhere
    assert m.positions.dtype == np.float64 and m.frames == 5 and m.L == 4
    assert m.names is None and m.rate is None and m.source_units == "m" and m.units == "m"
    assert m.present.sum() == 18 and not m.present[1, 2] and not m.present[4, 0]
    # float32 and a single (L, 3) frame are accepted; units apply when the source is declared.
    np.save(path, frames[0].astype(np.float32))
    one = load_marker_frames(path, units="mm", source_units="m")
    assert one.positions.shape == (1, 4, 3) and one.source_units == "m" and one.units == "mm"
    np.testing.assert_array_equal(
        one.positions[0], frames[0].astype(np.float32).astype(float) * 1000
    )


def test_npy_bad_input(frames, tmp_path):
    path = tmp_path / "bad.npy"
    np.save(path, frames[..., :2])
    with pytest.raises(
        MarkerFileError, match=r"bad.npy: .*\(frames, L, 3\).* got shape \(5, 4, 2\)"
    ):
        load_marker_frames(path)
    np.save(path, frames.ravel())
    with pytest.raises(MarkerFileError, match="got shape"):
        load_marker_frames(path)
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(MarkerFileError, match="bad.npy: cannot read as .npy"):
        load_marker_frames(path)  # never unpickled
    np.save(path, frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(MarkerFileError, match="bad.npy: cannot read as .npy"):
        load_marker_frames(path)
    path.write_bytes(b"not an array at all")
    with pytest.raises(MarkerFileError, match="bad.npy"):
        load_marker_frames(path)
    x = frames.copy()
    x[:, 3] = np.nan
    np.save(path, x)
    with pytest.raises(MarkerFileError, match=r"1 marker\(s\) missing in every frame: marker 3"):
        load_marker_frames(path)
    x = frames.copy()
    x[2, 1, 0] = np.inf
    np.save(path, x)
    with pytest.raises(MarkerFileError, match="frame 2, marker 1 has an infinite coordinate"):
        load_marker_frames(path)
    np.save(path, np.zeros((0, 4, 3)))
    with pytest.raises(MarkerFileError, match="no frames"):
        load_marker_frames(path)
    np.save(path, frames)
    with pytest.raises(MarkerFileError, match="no marker labels"):
        load_marker_frames(path, names=["a"])


# --- .csv ----------------------------------------------------------------------------------------


def write_csv(path, x, header=None, sep=","):
    lines = [] if header is None else [sep.join(header)]
    for row in x.reshape(x.shape[0], -1):
        lines.append(sep.join("" if np.isnan(v) else repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("style", ["{}_x", "{}:X", "{}.x", "{} X"])
def test_csv_round_trip_with_header(frames, tmp_path, style):
    names = ["Male:LFWT", "RFWT", "C7", "T10"]
    header = [
        style.format(n).replace("X", ax.upper()).replace("x", ax) for n in names for ax in "xyz"
    ]
    path = tmp_path / "frames.csv"
    write_csv(path, frames, header)
    m = load_marker_frames(path)
    np.testing.assert_array_equal(m.positions, frames)
    assert m.names == names and m.rate is None and m.frames == 5


def test_csv_without_header_and_with_frame_columns(frames, tmp_path):
    path = tmp_path / "frames.csv"
    write_csv(path, frames)
    m = load_marker_frames(path, units="cm", source_units="mm")
    np.testing.assert_array_equal(m.positions, frames / 10)
    assert m.names is None and m.source_units == "mm"
    # Leading frame/time columns are skipped, a BOM and trailing separators tolerated.
    header = ["Frame", "Time"] + [f"M{i}_{a}" for i in range(4) for a in "xyz"]
    rows = [",".join(header) + ","]
    for k, row in enumerate(frames.reshape(5, -1)):
        cells = ["" if np.isnan(v) else repr(float(v)) for v in row]
        rows.append(",".join([str(k + 1), f"{k / 120:.5f}", *cells]) + ",")
    path.write_text("\ufeff" + "\n".join(rows) + "\n\n")
    m = load_marker_frames(path, names=["M3", "M0"])
    assert m.names == ["M3", "M0"]
    np.testing.assert_array_equal(m.positions, frames[:, [3, 0]])


def test_csv_fully_missing_frame_is_a_frame(frames, tmp_path):
    x = frames.copy()
    x[0] = np.nan
    path = tmp_path / "gap.csv"
    write_csv(path, x)
    m = load_marker_frames(path)
    assert m.frames == 5 and np.isnan(m.positions[0]).all()
    # A sample with one coordinate missing is missing as a whole.
    path.write_text("1,2,3,4,,6\n1,2,3,4,5,6\n")
    m = load_marker_frames(path)
    assert np.isnan(m.positions[0, 1]).all() and not np.isnan(m.positions[0, 0]).any()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "the file is empty"),
        ("a_x,a_y,a_z\n", "no frames"),
        ("a_x,a_y,a_z\n1,2,x\n", "line 2, column 3 (a_z): 'x' is not a number"),
        ("1,2,3\n4,5,abc\n", "line 2, column 3: 'abc' is not a number"),
        ("1,2,3,4\n", "line 1 has 4 columns, not 3 per marker"),
        ("1,2,3\n4,5\n", "line 2 has 2 columns, expected 3"),
        ("1,2,3\n4,5,6,7\n", "line 2 has 4 columns, expected 3"),
        ("a_x,a_y\n1,2\n", "header has 2 coordinate columns"),
        ("a_x,a_z,a_y\n1,2,3\n", "header columns 1..3 ['a_x', 'a_z', 'a_y'] are not one marker's"),
        ("a_x,b_y,a_z\n1,2,3\n", "are not one marker's x, y, z"),
        ("1,2,3\n,,\n4,5,6\n7,,9\n", None),  # fine: gaps
        ("1,2,3,,,\n4,5,6,,,\n", "1 marker(s) missing in every frame: marker 1"),
        ("a_x,a_y,a_z,b_x,b_y,b_z\n1,2,3,,,\n", "missing in every frame: marker 1 ('b')"),
        ("1,2,inf\n", "frame 0, marker 0 has an infinite coordinate"),
    ],
)
def test_csv_bad_input(text, message, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    if message is None:
        assert load_marker_frames(path).frames == 4
        return
    with pytest.raises(MarkerFileError) as info:
        load_marker_frames(path)
    assert str(info.value).startswith("bad.csv: ") and message in str(info.value)


def test_csv_not_text(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(MarkerFileError, match="not a UTF-8 text file"):
        load_marker_frames(path)


def test_missing_names_are_listed(frames, tmp_path):
    path = tmp_path / "frames.csv"
    write_csv(path, frames, [f"{n}_{a}" for n in ["A", "B", "C", "D"] for a in "xyz"])
    with pytest.raises(MarkerFileError, match=r"frames.csv lacks 'E', 'F' \(its labels: 'A', 'B'"):
        load_marker_frames(path, names=["A", "E", "F"])
    assert issubclass(MarkerFileError, MarkerError)


# --- files and formats ---------------------------------------------------------------------------


def test_unknown_format_and_unreadable_paths(tmp_path):
    with pytest.raises(
        MarkerFileError,
        match=r"x.trc: unknown marker file format 'trc'; use one of .npy, .csv, .c3d",
    ):
        load_marker_frames(tmp_path / "x.trc")
    with pytest.raises(MarkerFileError, match="unknown marker file format '.none.'"):
        load_marker_frames(tmp_path / "frames")
    with pytest.raises(MarkerFileError, match="absent.c3d: cannot read file .no such file"):
        load_marker_frames(tmp_path / "absent.c3d")
    folder = tmp_path / "folder.c3d"
    folder.mkdir()
    with pytest.raises(MarkerFileError, match="not a regular file"):
        load_marker_frames(folder)  # ezc3d would never return on a directory
    with pytest.raises(MarkerFileError, match="'furlong' is not a length unit"):
        load_marker_frames(tmp_path / "x.npy", units="furlong")


# --- .c3d (the CMU recordings) ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def c3d_85_02():
    return load_marker_frames(cmu("85_02"), units="mm")


def test_c3d_cmu_85_02(c3d_85_02):
    m = c3d_85_02
    assert m.frames == 810 and m.L == 41 and m.rate == 120.0
    assert m.source_units == "mm" and m.units == "mm"
    assert m.names[0] == "Male:LFWT" and len(set(m.names)) == 41
    assert m.positions.dtype == np.float64 and not np.isnan(m.positions).any()  # no gaps
    # A person in a lab, in mm, Z up: the markers span roughly 0.1 .. 2 m in height.
    z = m.positions[..., 2]
    assert 0 < np.median(z) < 2000 and np.ptp(z) > 500


def test_c3d_units_are_converted(c3d_85_02):
    path = cmu("85_02")
    metres = load_marker_frames(path)
    assert metres.units == "m" and metres.source_units == "mm"
    np.testing.assert_array_equal(metres.positions, c3d_85_02.positions / 1000)
    cm = load_marker_frames(path, units="cm")
    np.testing.assert_array_equal(cm.positions, c3d_85_02.positions / 10)
    # Overriding a file's declared units.
    forced = load_marker_frames(path, units="mm", source_units="m")
    np.testing.assert_array_equal(forced.positions, c3d_85_02.positions * 1000)


def test_c3d_select_by_layout_names(c3d_85_02):
    m = load_marker_frames(cmu("85_02"), names=["RFWT", "Male:LFWT", "C7"], units="mm")
    assert m.names == ["RFWT", "Male:LFWT", "C7"] and m.positions.shape == (810, 3, 3)
    cols = [c3d_85_02.names.index(s) for s in ["Male:RFWT", "Male:LFWT", "Male:C7"]]
    np.testing.assert_array_equal(m.positions, c3d_85_02.positions[:, cols])
    with pytest.raises(MarkerFileError, match=r"85_02.c3d lacks 'NOPE'"):
        load_marker_frames(cmu("85_02"), names=["C7", "NOPE"])
    with pytest.raises(MarkerFileError, match="names must be a list of labels"):
        load_marker_frames(cmu("85_02"), names="C7")


@pytest.mark.parametrize(
    ("name", "frames", "L"), [("01_01", 2751, 42), ("85_02", 810, 41), ("85_12", 4499, 41)]
)
def test_c3d_cmu_frame_counts(name, frames, L):
    m = load_marker_frames(cmu(name))
    assert m.positions.shape == (frames, L, 3) and m.rate == 120.0 and m.source_units == "mm"
    assert len(m.names) == L and all(m.names)


def test_c3d_cmu_01_01_gaps_become_nan():
    path = cmu("01_01")
    import ezc3d

    m = load_marker_frames(path)
    assert m.frames == 2751 and m.L == 42 and m.rate == 120.0 and m.source_units == "mm"
    assert "RBAC-1" in m.names
    missing = ~m.present
    assert 0.02 < missing.mean() < 0.03
    # Every sample ezc3d reports with a negative residual is NaN here, and only those.
    raw = ezc3d.c3d(str(path))
    residual = raw["data"]["meta_points"]["residuals"][0].T
    np.testing.assert_array_equal(missing, residual < 0)
    np.testing.assert_array_equal(np.isnan(m.positions).any(axis=2), missing)
    worst = int(np.argmax(missing.mean(axis=0)))
    assert missing[:, worst].mean() > 0.99  # present in only a few frames: kept, not rejected
    good = ~missing
    points = raw["data"]["points"][:3].transpose(2, 1, 0)
    np.testing.assert_array_equal(m.positions[good], points[good] / 1000)


def test_c3d_all_zero_points_are_missing(tmp_path):
    src = cmu("85_02")
    # Rewrite one stored sample as (0, 0, 0) in place: frame 3, point 5 (float storage, 16 bytes
    # per point: x, y, z, residual/camera word).
    data = bytearray(src.read_bytes())
    offset = (19 - 1) * 512 + (3 * 41 + 5) * 16
    data[offset : offset + 12] = bytes(12)
    path = tmp_path / "zeroed.c3d"
    path.write_bytes(bytes(data))
    m = load_marker_frames(path)
    assert np.isnan(m.positions[3, 5]).all() and (~m.present).sum() == 1


def test_c3d_truncated_and_garbage(tmp_path):
    data = cmu("85_02").read_bytes()
    path = tmp_path / "cut.c3d"
    for size in (len(data) // 2, len(data) - 100):
        path.write_bytes(data[:size])
        with pytest.raises(MarkerFileError, match=r"cut.c3d: C3D file is truncated .*810 frames"):
            load_marker_frames(path)
    for size in (0, 10, 600, 2000):
        path.write_bytes(data[:size])
        with pytest.raises(MarkerFileError, match="cut.c3d: "):
            load_marker_frames(path)
    path.write_bytes(b"hello world\n" * 100)
    with pytest.raises(MarkerFileError, match="not a C3D file"):
        load_marker_frames(path)
