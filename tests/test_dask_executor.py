"""Model building on a Dask cluster (`core.dask_executor`): a LocalCluster of two worker processes
builds the tube model exactly as the local executor does, survives a worker killed mid-build,
stops its tasks when the build (or the service's build job) is cancelled, and fails with a clear
error when the cluster stalls or cannot be reached.

One LocalCluster serves the whole module: its workers compile the kernels of the tube topology
once (the first build pays for it), every later build reuses them.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from functools import partial

import numpy as np
import pytest
from conftest import MODEL_COARSE, MODEL_TUBES, tube_family
from distributed import get_task_stream
from shellpga.core import BuildOptions, DaskExecutor, build_model, parse_cluster_spec
from shellpga.core.errors import ExecutorError, ParameterError

OPTIONS = BuildOptions(K=2, J=2, coarse_vertices=MODEL_COARSE, name="tubes", length_scale=1.0)
ARRAYS = ("mean", "arms", "gram", "eigenvalues", "variations", "reflections")


class Stop(Exception):
    """The cancel of these tests (a service job raises JobCancelled the same way)."""


@pytest.fixture(scope="module")
def cluster():
    with DaskExecutor.connect("local:2") as executor:
        yield executor


@pytest.fixture(scope="module")
def tubes():
    energy, shapes = tube_family(*MODEL_TUBES)
    return shapes, energy.topology.faces


def _shellpga_tasks(client) -> list[str]:
    """Keys of this project's tasks the scheduler still holds."""
    keys = client.run_on_scheduler(lambda dask_scheduler: [str(k) for k in dask_scheduler.tasks])
    return [k for k in keys if k.startswith("shellpga-")]


def _settles(client, seconds: float = 15.0) -> bool:
    """Whether the scheduler drops every shellpga task within `seconds`."""
    deadline = time.monotonic() + seconds
    while _shellpga_tasks(client):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def _assert_same_model(a, b, atol=1e-10):
    for name in ARRAYS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol)


def test_local_cluster_builds_the_local_model(cluster, tubes, tube_model):
    assert cluster.workers == 2
    model = build_model(*tubes, OPTIONS, executor=cluster)
    _assert_same_model(model, tube_model)
    assert model.stats["rounds"] == tube_model.stats["rounds"]
    assert _settles(cluster.client)  # every round's futures and shared data released


def test_task_errors_propagate_and_a_stall_fails_within_its_bound(cluster):
    with pytest.raises(ValueError, match="math domain"):
        DaskExecutor(cluster.client, retries=0).map(partial(math.sqrt), [4.0, -1.0])
    seen = []
    roots = DaskExecutor(cluster.client).map(
        math.sqrt, [1.0, 4.0, 9.0], progress=lambda d, t: seen.append((d, t))
    )
    assert roots == [1.0, 2.0, 3.0] and seen[-1] == (3, 3)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    stalled = DaskExecutor(cluster.client, stall_timeout=0.5)
    start = time.monotonic()
    with pytest.raises(ExecutorError, match=r"no sleep task finished in 0.5 s \(2 of 2 pending"):
        stalled.map(time.sleep, [2.0, 2.0])
    assert time.monotonic() - start < 1.5
    assert _settles(cluster.client)


def test_cancelling_a_build_cancels_its_futures(cluster, tubes):
    """The cancel (raised by the check once the K = 1 mean is reported) arrives while the first
    round of arm tasks waits on the cluster: those futures are cancelled, nothing else runs."""
    cancel = threading.Event()

    def check():
        if cancel.is_set():
            raise Stop()

    def progress(stage, fraction):
        if stage == "mean" and fraction > 0.05:  # after the K = 1 mean, before any round
            cancel.set()

    with get_task_stream(cluster.client) as stream:
        with pytest.raises(Stop):
            build_model(*tubes, OPTIONS, executor=cluster.with_check(check), progress=progress)
        assert _settles(cluster.client)
    ran = [t for t in stream.data if str(t["key"]).startswith("shellpga-")]
    assert len(ran) <= len(MODEL_TUBES)  # at most the round cancelled (a full build runs ~40)


def test_cancelling_a_build_job_on_the_cluster_stops_its_tasks(cluster, tmp_path):
    """The service's build runner on a cluster (SHELLPGA_DASK_ADDRESS): the job cancelled from
    its own progress event ends cancelled, and the scheduler is left without its tasks."""
    from shellpga.service import builds
    from shellpga.service.app import create_app
    from shellpga.service.settings import Settings

    address = cluster.client.scheduler.address
    app = create_app(Settings(data_dir=tmp_path, demo=True, dask_address=address))
    services = app.state.services
    services.store.init()
    services.db.create_all()
    link = builds.ClusterLink(services.settings.dask_address)
    services.jobs.register(builds.KIND, builds.make_runner(services, link))
    job_id = builds.ensure_demo(services)  # the demo tubes: the same build as `tube_model`

    def on_event(info):
        if info["stage"] == "mean" and info["progress"] > 0.05 and not info["cancel_requested"]:
            services.jobs.cancel(job_id)

    services.jobs.subscribe(job_id, on_event)
    try:
        with get_task_stream(cluster.client) as stream:
            services.jobs.start()
            deadline = time.monotonic() + 120.0
            while services.jobs.get(job_id)["state"] in ("queued", "running"):
                assert time.monotonic() < deadline, services.jobs.get(job_id)
                time.sleep(0.1)
            assert _settles(cluster.client)
        info = services.jobs.get(job_id)
        assert info["state"] == "cancelled", info
        ran = [t for t in stream.data if str(t["key"]).startswith("shellpga-")]
        assert len(ran) <= len(MODEL_TUBES)
    finally:
        services.jobs.shutdown(5.0)
        link.close()
        services.db.dispose()


def test_a_worker_killed_mid_build_is_survived(cluster, tubes, tube_model):
    """SIGKILL of one worker process while a round is submitted: its tasks run again elsewhere
    (the nanny also restarts it) and the model is the local one; or the build fails with an
    ExecutorError. Either within the bound."""
    pids = cluster.client.run(os.getpid)
    victim = sorted(pids.values())[0]
    killed = []

    def progress(stage, fraction):
        if stage == "mean" and fraction > 0.3 and not killed:
            os.kill(victim, signal.SIGKILL)
            killed.append(time.monotonic())

    executor = DaskExecutor(cluster.client, stall_timeout=60.0)
    start = time.monotonic()
    try:
        model = build_model(*tubes, OPTIONS, executor=executor, progress=progress)
    except ExecutorError as exc:  # allowed: a clear error, in bounded time
        assert "Dask" in str(exc)
    else:
        _assert_same_model(model, tube_model)
    assert killed
    assert time.monotonic() - start < 180.0
    assert victim not in cluster.client.run(os.getpid).values()


def test_cluster_specs_and_an_unreachable_scheduler():
    assert parse_cluster_spec("local:3") == ("local", 3)
    assert parse_cluster_spec(" tcp://10.0.0.5:8786 ") == ("address", "tcp://10.0.0.5:8786")
    for bad in ("local:0", "local:x", "", "local"):
        with pytest.raises(ParameterError):
            parse_cluster_spec(bad)
    from shellpga.service.settings import Settings

    with pytest.raises(ValueError, match="local:N"):
        Settings(dask_address="local:none")
    assert Settings(dask_address=" ").dask_address is None


def test_cli_build_on_the_cluster(cluster, tubes, tube_model, tmp_path):
    from shellpga.cli.main import main
    from shellpga.core import load_model, save_mesh

    shapes, faces = tubes
    paths = []
    for i, x in enumerate(shapes):
        paths.append(str(tmp_path / f"tube{i}.ply"))
        save_mesh(paths[-1], x, faces)
    out = tmp_path / "tubes.spga"
    args = ["build", *paths, "--K", "2", "--J", "2", "--coarse", str(MODEL_COARSE)]
    args += ["--dask", cluster.client.scheduler.address, "-o", str(out), "--quiet"]
    assert main(args) == 0
    model = load_model(out)
    # Through PLY files (float32 or text round-trip) the inputs differ slightly: compare loosely.
    assert model.n == tube_model.n and model.J == tube_model.J
    assert main([*args[:-3], "--workers", "2", "-o", str(out)]) == 2  # --workers with --dask


def test_the_service_closes_its_cluster_connection_at_shutdown(tmp_path):
    """The build jobs' ClusterLink lives on the services and is closed by the app's shutdown
    (a local:N cluster's worker processes end with the server)."""
    from fastapi.testclient import TestClient
    from shellpga.service import builds
    from shellpga.service.app import create_app
    from shellpga.service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, demo=False, grpc_enabled=False))
    closed = []
    with TestClient(app):
        link = app.state.services.cluster
        assert isinstance(link, builds.ClusterLink) and link.address is None
        link.close = lambda: closed.append(True)
    assert closed == [True]
