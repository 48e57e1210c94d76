r"""`DaskExecutor`: the independent tasks of a model build's rounds on a Dask distributed cluster.

The same seam as `LocalExecutor` (`Executor.map(fn, items)`, results in item order), so the
statistics do not know where their tasks run. The cluster is a scheduler address
(`dask.distributed.Client(address)`, e.g. "tcp://host:8786") or a `LocalCluster` of N worker
processes with one thread each ("local:N"). dask is imported only here, and only when an executor
is made: core works without it.

What travels. `fn` is a `functools.partial` of a module-level task function whose bound
arguments are what every task of the round shares (the energy, the mean, the Newton options); it
goes to the scheduler once per round as one task's data (not scattered: a task can be recomputed
when the worker holding its result dies, scattered data cannot), and each worker fetches it once
from a peer. Each task carries only its item (an arm, an eigenvector) in its own spec, so the
scheduler can rerun it on another worker when one is lost. Newton steps run inside a task: nothing travels per step. The energy pickles as faces and
parameters and is rebuilt once per worker process and topology (`shell_energy.shell_energy_for`);
the jitted kernels compile once per process and array shape, and every task hands the worker the
client's folder of compiled kernels (`jax_config`, where the client set one), so a fresh worker on the same
machine (or on a shared path) loads compiled kernels instead of compiling them.

Determinism. Results come back in item order and every reduction (mean update, Gram matrix,
Schur solves) runs on the client exactly as with the local executor: the same inputs give the same
model up to the round-off of the task arithmetic in another process.

Failures. A task that raises is retried `retries` times, then its exception is raised here. A lost
worker's tasks are rescheduled by the scheduler (a task that has killed
`distributed.scheduler.allowed-failures` workers is given up: `ExecutorError`). A round in which no
task finishes for `stall_timeout` seconds (no workers left, a hung task) fails with
`ExecutorError`. While waiting, `check()` is called every `poll` seconds; when it raises (a job
cancelled through the service) the round's futures are cancelled and the exception propagates.
A task already running finishes its current call on the worker (Dask does not interrupt a
running thread) and its result is dropped; queued tasks never start.
"""

from __future__ import annotations

import functools
import time
import uuid
from collections.abc import Callable, Iterable
from typing import Any

from ..errors import ExecutorError, ParameterError

#: Seconds a round may go without any task finishing before it fails.
DEFAULT_STALL_TIMEOUT = 600.0
#: Seconds to reach a scheduler.
CONNECT_TIMEOUT = 30.0

# The compilation cache directory this (worker) process was pointed at by a task.
_worker_cache_dir: list[str | None] = []


def _configure_worker(cache_dir: str | None) -> None:
    """Point this process's JAX compilation cache at the client's directory, once."""
    if _worker_cache_dir and _worker_cache_dir[0] == cache_dir:
        return
    from .. import jax_config

    if cache_dir:
        jax_config.enable_compilation_cache(cache_dir)
    _worker_cache_dir[:] = [cache_dir]


class _Shared:
    """A round's shared part (`fn`) as one opaque value of the task graph."""

    def __init__(self, fn: Callable[[Any], Any]):
        self.fn = fn


def _hold(shared: _Shared) -> _Shared:
    """The task that holds a round's shared part on a worker, for its tasks to fetch."""
    return shared


def run_task(item: Any, shared: _Shared, cache_dir: str | None) -> Any:
    """shared.fn(item) on a worker: the task every `DaskExecutor.map` submits."""
    _configure_worker(cache_dir)
    return shared.fn(item)


def task_name(fn: Callable) -> str:
    """The name of fn's task function, through partials (task keys, profiles)."""
    while isinstance(fn, functools.partial):
        fn = fn.func
    return getattr(fn, "__name__", "task").strip("_<>") or "task"


def parse_cluster_spec(spec: str) -> tuple[str, int | str]:
    """("local", N) for "local:N", ("address", spec) for a scheduler address."""
    spec = spec.strip()
    if spec.lower().startswith("local:"):
        n = spec.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise ParameterError(f"--dask local:N needs a worker count N >= 1, got {spec!r}")
        return "local", int(n)
    if not spec or spec.lower() == "local":
        raise ParameterError(
            f"a Dask cluster is 'local:N' or a scheduler address (tcp://host:8786), got {spec!r}"
        )
    return "address", spec


class DaskExecutor:
    """`Executor` on a Dask cluster (see the module docstring).

    client: a `distributed.Client`; `check`: called while waiting, raises to cancel; `retries`:
    reruns of a task that raised; `stall_timeout`: seconds without a finished task before a round
    fails. `connect(spec)` makes one (and owns its client and cluster: `close()`).
    """

    def __init__(
        self,
        client,
        *,
        check: Callable[[], None] | None = None,
        retries: int = 2,
        stall_timeout: float = DEFAULT_STALL_TIMEOUT,
        poll: float = 0.2,
        _owned: tuple = (),
    ):
        from .. import jax_config

        if int(retries) != retries or retries < 0:
            raise ParameterError(f"retries must be an integer >= 0, got {retries}")
        if not stall_timeout > 0:
            raise ParameterError(f"stall_timeout must be > 0 seconds, got {stall_timeout}")
        self.client = client
        self.check = check
        self.retries = int(retries)
        self.stall_timeout = float(stall_timeout)
        self.poll = float(poll)
        self.cache_dir = jax_config.compilation_cache_dir()
        self._owned = _owned

    @classmethod
    def connect(cls, spec: str, **options) -> DaskExecutor:
        """An executor on "local:N" (a new LocalCluster: N processes, one thread each) or on the
        scheduler at an address; raises ExecutorError when the scheduler cannot be reached."""
        kind, value = parse_cluster_spec(spec)
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ExecutorError(
                "the Dask executor needs dask.distributed: pip install 'shellpga[dask]'"
            ) from exc

        if kind == "local":
            cluster = LocalCluster(
                n_workers=int(value),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
            client = Client(cluster)
            return cls(client, _owned=(client, cluster), **options)
        try:
            client = Client(value, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler at {value}: {exc}") from None
        return cls(client, _owned=(client,), **options)

    def with_check(self, check: Callable[[], None] | None) -> DaskExecutor:
        """The same cluster with another cancel check (one build job's); does not own it."""
        return DaskExecutor(
            self.client,
            check=check,
            retries=self.retries,
            stall_timeout=self.stall_timeout,
            poll=self.poll,
        )

    @property
    def workers(self) -> int:
        """Workers connected to the scheduler now."""
        return len(self.client.scheduler_info().get("workers", {}))

    @property
    def running(self) -> bool:
        """Whether the client is still connected."""
        return self.client.status == "running"

    def close(self) -> None:
        """Close the client and the LocalCluster this executor made (nothing when it was given)."""
        for thing in self._owned:
            thing.close()
        self._owned = ()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DaskExecutor({self.client.scheduler.address}, retries={self.retries})"

    # --- one round ---------------------------------------------------------------------------

    def map(self, fn: Callable, items: Iterable, progress=None) -> list:
        """[fn(item) for item in items] on the cluster, in order; a task's exception propagates.
        progress(done, total) after each finished task (an exception from it cancels the rest)."""
        items = list(items)
        if not items:
            return []
        client = self.client
        token = uuid.uuid4().hex[:12]
        name = task_name(fn)
        shared = client.submit(
            _hold, _Shared(fn), key=f"shellpga-{name}-shared-{token}", pure=False
        )
        futures = client.map(
            run_task,
            items,
            shared=shared,
            cache_dir=self.cache_dir,
            key=[f"shellpga-{name}-{token}-{i}" for i in range(len(items))],
            pure=False,
            retries=self.retries,
        )
        try:
            self._wait(futures, name, progress)
            return client.gather(futures)
        except BaseException:
            client.cancel(futures)
            raise
        finally:  # explicitly: a traceback kept somewhere must not keep results on the workers
            for f in futures:
                f.release()
            shared.release()

    def _wait(self, futures: list, name: str, progress=None) -> None:
        """Return when every future is done; raise on a task error, a stall or a cancel."""
        from distributed import KilledWorker, wait

        pending = list(futures)
        last = time.monotonic()
        while pending:
            if self.check is not None:
                self.check()
            try:
                done, not_done = wait(pending, timeout=self.poll, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done, not_done = set(), pending
            if done:
                last = time.monotonic()
                for f in done:
                    if f.status == "finished":
                        continue
                    try:
                        f.result()
                    except KilledWorker as exc:
                        raise ExecutorError(
                            f"Dask: task {f.key} ({name}) was running on every worker that died "
                            f"under it and was given up ({exc})"
                        ) from None
                    except Exception as exc:
                        if f.status == "cancelled":
                            raise ExecutorError(
                                f"Dask: task {f.key} ({name}) was cancelled by the cluster "
                                f"({type(exc).__name__}: {exc})"
                            ) from None
                        raise
            elif time.monotonic() - last > self.stall_timeout:
                raise ExecutorError(
                    f"Dask: no {name} task finished in {self.stall_timeout:g} s "
                    f"({len(not_done)} of {len(futures)} pending, {self.workers} worker(s) "
                    f"connected to {self.client.scheduler.address}); the cluster lost its "
                    "workers or a task hangs"
                )
            pending = list(not_done)
            if done and progress is not None:
                progress(len(futures) - len(pending), len(futures))
