"""The client installs on its own: `pip install clients/python` into a fresh virtual environment
(from PyPI: httpx, numpy, grpcio, protobuf, websockets), where jax, fastapi and shellpga are not
importable, and a small script there drives the real server over REST, WebSocket and gRPC."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from service_tests.helpers import REPO
from service_tests.test_service_fits import layout_ids, motion

pytestmark = pytest.mark.slow

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from shellpga_client import Client, NotFound

    url, target, frames_path = sys.argv[1:4]
    frames = np.load(frames_path)
    ids = json.loads(sys.argv[4])
    out = {}
    with Client(url, grpc_target=target) as c:
        (model,) = [m for m in c.list_models() if m.name == "tubes"]
        out["model"] = model.id
        mean = c.mean(model)
        out["projection"] = c.project(model, mean.vertices).alpha.tolist()
        session = c.create_fit(model, vertex_ids=ids)
        out["ws"] = [f.alpha.tolist() for f in c.stream(session, frames)]
        g = c.stream_grpc(frames, model=model.id, vertex_ids=ids)
        out["grpc"] = [f.alpha.tolist() for f in g]
        out["sequence"] = c.sequence(g.session_id, format="npz").alpha.tolist()
        try:
            c.get_model("0" * 64)
        except NotFound as exc:
            out["not_found"] = str(exc)
    print(json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """A fresh venv with only the client package installed (from a copy of clients/python)."""
    base = tmp_path_factory.mktemp("venv")
    src = base / "src"
    shutil.copytree(
        REPO / "clients" / "python",
        src,
        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"),
    )
    env_dir = base / "env"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True, timeout=120)
    python = env_dir / "bin" / "python"
    r = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return python


def test_installs_without_jax(venv):
    probe = (
        "import importlib.util as u, json; "
        "print(json.dumps({m: u.find_spec(m) is not None for m in "
        "['shellpga_client', 'httpx', 'grpc', 'websockets', 'numpy', 'jax', 'fastapi', 'shellpga']}))"
    )
    found = json.loads(subprocess.check_output([str(venv), "-c", probe], text=True, timeout=60))
    assert found == {
        "shellpga_client": True,
        "httpx": True,
        "grpc": True,
        "websockets": True,
        "numpy": True,
        "jax": False,
        "fastapi": False,
        "shellpga": False,
    }


def test_script_against_the_server(venv, server, client, built, tmp_path):
    model = built["model"]
    ids = layout_ids()
    frames = motion(50, ids)[:3]  # consecutive frames of a smooth motion, as recorded
    np.save(tmp_path / "frames.npy", frames)
    (tmp_path / "script.py").write_text(SCRIPT)
    r = subprocess.run(
        [
            str(venv),
            str(tmp_path / "script.py"),
            server.url,
            server.grpc_target,
            str(tmp_path / "frames.npy"),
            json.dumps(ids),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-3000:] + "\nserver log:\n" + server.log()[-5000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["model"] == model.id
    mean = client.mean(model)
    np.testing.assert_allclose(
        out["projection"], client.project(model, mean.vertices).alpha, atol=1e-9
    )
    np.testing.assert_allclose(out["grpc"], out["ws"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out["sequence"], out["grpc"])
    assert len(out["ws"]) == 3 and "0" * 64 in out["not_found"]
