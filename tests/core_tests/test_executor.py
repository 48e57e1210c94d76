"""The executor seam (core.executor): results in order, per-task progress, and a progress callback
that raises (a cancelled job) stopping the map -- and with it a model build -- within one task."""

from __future__ import annotations

import threading
import time

import pytest
from conftest import MODEL_COARSE, MODEL_TUBES, tube_family
from shellpga.core import BuildOptions, build_model
from shellpga.core.executors.executor import LocalExecutor


class Stop(Exception):
    pass


def _slow_square(x):
    time.sleep(0.01)
    return x * x


@pytest.mark.parametrize("workers", [1, 2])
def test_map_keeps_order_and_reports_every_task(workers):
    seen = []
    out = LocalExecutor(workers).map(
        _slow_square, range(7), progress=lambda d, t: seen.append((d, t))
    )
    assert out == [x * x for x in range(7)]
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)  # in the caller's order
    assert seen[-1] == (7, 7) and all(t == 7 for _, t in seen)
    assert LocalExecutor(workers).map(_slow_square, [], progress=lambda d, t: seen.append(0)) == []


@pytest.mark.parametrize("workers", [1, 2])
def test_an_exception_from_progress_stops_the_map(workers):
    started = []
    lock = threading.Lock()

    def task(x):
        with lock:
            started.append(x)
        time.sleep(0.02)
        return x

    def progress(done, total):
        if done >= 2:
            raise Stop

    with pytest.raises(Stop):
        LocalExecutor(workers).map(task, range(20), progress=progress)
    assert len(started) < 20  # the tasks not yet started were dropped


def test_a_task_exception_propagates_from_the_thread_pool():
    with pytest.raises(ZeroDivisionError):
        LocalExecutor(2).map(lambda x: 1 / x, [1.0, 0.0, 2.0])


def test_a_build_cancel_takes_effect_within_a_round():
    """The cancel raised from the build's progress at the first task of the first arm round stops
    the build there: fewer tasks ran than that one round has (one per arm)."""
    energy, shapes = tube_family(*MODEL_TUBES)
    ran = []

    class Counting(LocalExecutor):
        def map(self, fn, items, progress=None):
            def counted(item):
                ran.append(1)
                return fn(item)

            return super().map(counted, items, progress)

    reports = []

    def progress(stage, fraction):
        reports.append((stage, fraction))
        if ran:  # a task of the executor has finished: cancel
            raise Stop

    with pytest.raises(Stop):
        build_model(
            shapes,
            energy.topology.faces,
            BuildOptions(K=2, J=2, coarse_vertices=MODEL_COARSE),
            executor=Counting(),
            progress=progress,
        )
    assert len(ran) == 1 < len(MODEL_TUBES)
    assert reports[-1][0] == "mean" and reports[-1][1] > reports[-2][1]  # the task moved it
