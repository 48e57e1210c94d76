"""Decompression bombs against a real server (issue 27, item 1): compressed uploads are read
through `max_decompressed_bytes` (default: the upload limit); past it a 413 naming the limit comes
at once, the server's memory grows by about the limit at most, and it keeps serving."""

from __future__ import annotations

import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data, write_gzip_bomb

from .helpers import UPLOAD_LIMIT, assert_problem

MiB = 1 << 20
SETTING = "SHELLPGA_MAX_DECOMPRESSED_BYTES"
BIG_UPLOAD = 8_000_000
BIG_LIMIT = 4 * MiB


def peak_rss(server) -> int:
    """The server process's peak resident memory so far (VmHWM), in bytes."""
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")  # pragma: no cover


def horse_files(n: int):
    """n poses of the Sumner horse gallop (one connectivity), as the .obj.gz files they are."""
    paths = sorted(require_data("sumner-horse/gallop").glob("*.obj.gz"))[:n]
    assert len(paths) == n
    return [("files", (p.name, p.read_bytes(), "application/gzip")) for p in paths]


@pytest.fixture(scope="module")
def big_server(make_server):
    """A server with an 8 MB body limit and an explicit 4 MiB decompression limit."""
    return make_server(
        "limits", SHELLPGA_MAX_UPLOAD_BYTES=BIG_UPLOAD, SHELLPGA_MAX_DECOMPRESSED_BYTES=BIG_LIMIT
    )


def _post_bomb(client, path: Path, url: str = "/v1/datasets", field: str = "files"):
    with open(path, "rb") as f:
        start = time.perf_counter()
        r = client.post(url, files={field: (path.name, f, "application/gzip")})
        return r, time.perf_counter() - start


def test_bomb_dataset_upload_is_413_at_once(server, client, tmp_path):
    """Default limit (= the session server's 2 MB body limit): 1 GiB of spaces after a valid PLY
    header, a 1 MB upload."""
    bomb = write_gzip_bomb(tmp_path / "bomb.ply.gz", 1024 * MiB)
    assert bomb.stat().st_size < UPLOAD_LIMIT
    before = peak_rss(server)
    r, seconds = _post_bomb(client, bomb)
    assert_problem(r, 413, str(UPLOAD_LIMIT), SETTING, "bomb.ply.gz", code="payload_too_large")
    assert seconds < 1.0, seconds
    assert peak_rss(server) - before < UPLOAD_LIMIT + 32 * MiB
    assert client.get("/healthz").status_code == 200
    # still serving uploads: two real horse poses (.obj.gz, 1.5 MB expanded) fit the limit
    r = client.post("/v1/datasets", files=horse_files(2), data={"name": "horse2"})
    assert r.status_code == 201, r.text
    assert r.json()["n"] == 2
    client.delete(f"/v1/datasets/{r.json()['id']}")


def test_npz_bomb_names_the_setting(client):
    zeros = io.BytesIO()
    np.savez_compressed(zeros, vertices=np.zeros((1, 1_000_000, 3)), faces=np.zeros((1, 3), int))
    r = client.post("/v1/datasets", files={"files": ("bomb.npz", zeros.getvalue())})
    assert_problem(r, 413, "expands", str(UPLOAD_LIMIT), SETTING, code="payload_too_large")


def test_issue_bomb_3gb_with_an_explicit_limit(big_server, tmp_path):
    """The issue's file: a 3 MB gzip "PLY" of a valid header and 3 GB of spaces (it took the
    server from 0.24 GB to 9.7 GB and 45 s before a 422)."""
    client = big_server.client
    bomb = write_gzip_bomb(tmp_path / "issue.ply.gz", 3 * 1024 * MiB)
    assert 2 * MiB < bomb.stat().st_size < BIG_UPLOAD
    before = peak_rss(big_server)
    r, seconds = _post_bomb(client, bomb)
    assert_problem(r, 413, str(BIG_LIMIT), SETTING, code="payload_too_large")
    assert seconds < 1.0, seconds
    assert peak_rss(big_server) - before < BIG_LIMIT + 32 * MiB
    # two at once (they used to take the machine): each refused, memory about two limits
    results = []

    def post():
        with open(bomb, "rb") as f:
            results.append(client.post("/v1/datasets", files={"files": ("b.ply.gz", f)}))

    threads = [threading.Thread(target=post) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert [r.status_code for r in results] == [413, 413]
    assert peak_rss(big_server) - before < 2 * BIG_LIMIT + 32 * MiB
    assert client.get("/readyz").status_code == 200


def test_the_limit_is_shared_by_the_files_of_a_request(big_server):
    """The .gz files of one upload share the limit: 4 horse poses (3.1 MB expanded) fit 4 MiB, 6
    (4.6 MB) do not; the message names the limit and says so."""
    client = big_server.client
    r = client.post("/v1/datasets", files=horse_files(4), data={"name": "horse4"})
    assert r.status_code == 201, r.text
    stored = len(client.get("/v1/datasets").json()["datasets"])
    r = client.post("/v1/datasets", files=horse_files(6))
    assert_problem(r, 413, str(BIG_LIMIT), "together", SETTING)
    assert len(client.get("/v1/datasets").json()["datasets"]) == stored  # nothing stored


def test_bomb_projection_upload_is_413(server, client, built, tmp_path):
    bomb = write_gzip_bomb(tmp_path / "p.ply.gz", 512 * MiB)
    before = peak_rss(server)
    r, seconds = _post_bomb(client, bomb, f"/v1/models/{built['model_id']}/project", "file")
    assert_problem(r, 413, str(UPLOAD_LIMIT), SETTING, code="payload_too_large")
    assert seconds < 1.0, seconds
    assert peak_rss(server) - before < UPLOAD_LIMIT + 32 * MiB
    # a gzipped mesh within the limit is projected as before
    from shellpga.core import save_mesh

    from .helpers import tube_shapes

    shapes, faces = tube_shapes()
    path = tmp_path / "tube.ply.gz"
    save_mesh(path, shapes[1], faces)
    r = client.post(
        f"/v1/models/{built['model_id']}/project",
        files={"file": (path.name, path.read_bytes(), "application/gzip")},
    )
    assert r.status_code == 200, r.text
    assert len(r.json()["alpha"]) >= 1
