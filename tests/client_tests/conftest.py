"""Fixtures of the client tests: one real server (uvicorn in a subprocess, REST, WebSocket and
gRPC; `service_tests.helpers.Server`) for the whole package, driven by the real
`shellpga_client` (imported from clients/python, as installed), and the small tube model built
through the client once."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from service_tests.helpers import BUILD, REPO, UPLOAD_LIMIT, Server, mesh_bytes, tube_shapes

CLIENT_SRC = REPO / "clients" / "python"
if str(CLIENT_SRC) not in sys.path:
    sys.path.insert(0, str(CLIENT_SRC))


@pytest.fixture(scope="package")
def server(tmp_path_factory):
    """The server of the client tests (no keys, a 2 MB body limit, gRPC on a free port)."""
    srv = Server(
        tmp_path_factory.mktemp("client-server") / "data",
        {"SHELLPGA_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT)},
        "client-server",
    ).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="package")
def client(server):
    from shellpga_client import Client

    with Client(server.url, grpc_target=server.grpc_target, timeout=300.0) as c:
        yield c


@pytest.fixture(scope="package")
def tube_dir(tmp_path_factory) -> Path:
    """The five training tubes of the service tests, as PLY files."""
    d = tmp_path_factory.mktemp("tubes")
    shapes, faces = tube_shapes()
    for i, x in enumerate(shapes):
        (d / f"tube{i}.ply").write_bytes(mesh_bytes(x, faces))
    return d


@pytest.fixture(scope="package")
def built(client, tube_dir) -> dict:
    """The dataset uploaded from files and the model built with a progress callback:
    {"dataset", "model", "seen" (every Job state the callback got)}."""
    dataset = client.upload_dataset(sorted(tube_dir.glob("*.ply")), name="tubes")
    seen = []
    model = client.build_model(dataset, **BUILD, name="tubes", progress=seen.append, timeout=300)
    return {"dataset": dataset, "model": model, "seen": seen}
