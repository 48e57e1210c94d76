"""Helpers of the service tests against a real server: uvicorn in a subprocess on a free loopback port, driven
over HTTP with httpx.

`Server` starts `uvicorn --factory shellpga.service.app:create_app` with a data directory of its
own and the settings in its environment (SHELLPGA_*; the JAX compilation cache is passed on, so
the server does not recompile what the tests compiled before). The session fixture `server` has
the demo off and a 2 MB body limit; `built` uploads the five test tubes and builds the small
model (K = 2, J = 2, 120 coarse vertices, ~20 s) as a job once per session, watching its progress
by polling and by Server-Sent Events at the same time.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from shellpga.core import DEMO_GRID, DEMO_TUBES
from shellpga.service.builds import DEMO_BUILD

REPO = Path(__file__).resolve().parents[2]

#: The body limit of the session server (small, so an oversized upload is cheap to send).
UPLOAD_LIMIT = 2_000_000

#: The session model: the demo model's tubes, grid and build parameters (tests/conftest.py's
#: `tube_model` too), so every server of the tests compiles the same kernels.
TUBES, GRID, BUILD = DEMO_TUBES, DEMO_GRID, dict(DEMO_BUILD)


def tube_shapes(tubes=TUBES, grid=GRID):
    from shellpga.core import tube_faces, tube_vertices

    faces = tube_faces(*grid)
    return np.stack([tube_vertices(*grid, bend=b, twist=t) for b, t in tubes]), faces


def mesh_bytes(vertices, faces, fmt: str = "ply") -> bytes:
    """A mesh file's bytes, written by shellpga.core.save_mesh."""
    import tempfile

    from shellpga.core import save_mesh

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"m.{fmt}"
        save_mesh(path, vertices, faces)
        return path.read_bytes()


def npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def tube_files(tubes=TUBES, grid=GRID, fmt="ply"):
    """Multipart `files` of the tubes as mesh files."""
    shapes, faces = tube_shapes(tubes, grid)
    return [
        ("files", (f"tube{i}.{fmt}", mesh_bytes(x, faces, fmt), "application/octet-stream"))
        for i, x in enumerate(shapes)
    ]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_env(data_dir: Path, extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SHELLPGA_")}
    env.update(
        JAX_PLATFORMS="cpu",
        SHELLPGA_JAX_CACHE=os.environ.get("SHELLPGA_JAX_CACHE", str(REPO / ".jax_cache")),
        SHELLPGA_DATA_DIR=str(data_dir),
        SHELLPGA_HOST="127.0.0.1",
        SHELLPGA_DEMO="0",
        SHELLPGA_SHUTDOWN_GRACE_SECONDS="2",
        # gRPC on a free port (servers run side by side); `Server.grpc_target` reads it back
        SHELLPGA_GRPC_PORT="0",
    )
    env.update(extra or {})
    return env


class Server:
    """One uvicorn process serving `create_app()` on `data_dir` (restartable): uvicorn's own
    command line, or `shellpga serve` with `cli`."""

    def __init__(
        self,
        data_dir: Path,
        env: dict | None = None,
        name: str = "server",
        args: tuple = (),
        cli: bool = False,
    ):
        self.args = tuple(str(a) for a in args)  # more uvicorn options (e.g. --ws-ping-interval)
        self.cli = cli  # run `shellpga serve` (its own uvicorn server) instead of uvicorn's CLI
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.extra_env = dict(env or {})
        self.name = name
        self.proc: subprocess.Popen | None = None
        self.client: httpx.Client | None = None
        self.url = ""
        self.starts = 0
        self.log_path: Path | None = None

    def start(self, timeout: float = 120.0) -> Server:
        for _ in range(3):  # the free port may be taken in between: try another
            port = free_port()
            self.starts += 1
            self.log_path = self.data_dir.parent / f"{self.name}-{self.starts}.log"
            env = server_env(self.data_dir, {"SHELLPGA_PORT": str(port), **self.extra_env})
            if self.cli:
                command = [sys.executable, "-m", "shellpga.cli.main", "serve"]
            else:
                command = [sys.executable, "-m", "uvicorn", "--factory"]
                command.append("shellpga.service.app:create_app")
            with open(self.log_path, "wb") as log:
                self.proc = subprocess.Popen(
                    [*command, "--host", "127.0.0.1", "--port", str(port), *self.args],
                    env=env,
                    cwd=str(self.data_dir.parent),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            self.url = f"http://127.0.0.1:{port}"
            if self._wait_ready(timeout):
                self.client = httpx.Client(base_url=self.url, timeout=120.0)
                return self
            if "address already in use" not in self.log().lower():
                break
        raise RuntimeError(f"{self.name} did not start; its log:\n{self.log()[-4000:]}")

    def _wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return True
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        return False

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    @property
    def grpc_target(self) -> str:
        """host:port of this start's gRPC server (from its "gRPC listening on" log line)."""
        found = re.findall(r"gRPC listening on (\S+)", self.log())
        if not found:
            raise RuntimeError(
                f"{self.name} logged no gRPC address; its log:\n{self.log()[-2000:]}"
            )
        return found[-1]

    def _close_client(self):
        if self.client is not None:
            self.client.close()
            self.client = None

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (a clean shutdown) and wait."""
        self._close_client()
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def kill(self) -> None:
        """SIGKILL: the process ends mid-whatever, as in a crash."""
        self._close_client()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(30)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def read_events(client: httpx.Client, path: str, timeout: float = 120.0, headers=None):
    """The Server-Sent Events of `path` as [(event, data as JSON)], until the stream ends."""
    events = []
    with client.stream("GET", path, timeout=timeout, headers=headers) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        event, data = None, []
        for line in r.iter_lines():
            if line.startswith(":"):
                continue
            if line == "":
                if data:
                    events.append((event or "message", json.loads("\n".join(data))))
                event, data = None, []
                continue
            field, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if field == "event":
                event = value
            elif field == "data":
                data.append(value)
    return events


def wait_job(client: httpx.Client, job_id: str, timeout: float = 180.0, states=None) -> dict:
    """Poll a job until it is in one of `states` (default: any final state)."""
    states = states or {"succeeded", "failed", "cancelled"}
    deadline = time.monotonic() + timeout
    while True:
        info = client.get(f"/v1/jobs/{job_id}").json()
        if info["state"] in states:
            return info
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {info['state']} after {timeout} s: {info}")
        time.sleep(0.1)


def assert_problem(r: httpx.Response, status: int, *words: str, code: str | None = None) -> dict:
    """`r` is a Problem response with `status` whose detail names all `words` (case-blind)."""
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) >= {"detail", "code"}, body
    detail = body["detail"].lower()
    for w in words:
        assert w.lower() in detail, (w, body)
    if code is not None:
        assert body["code"] == code, body
    assert "traceback" not in r.text.lower()
    return body
