"""The seam through which the independent tasks of a model-building round run.

Relaxing the n arms of a spider, the reflections and the weighted averages of one round are
independent; they go through `Executor.map`. The embedded default runs them in this process (a
thread pool when given more than one worker: JAX and CHOLMOD release the GIL); `DaskExecutor`
(`dask_executor.py`) runs them on a Dask cluster. For that, `fn` is a picklable
`functools.partial` of a module-level task function: its bound arguments are the round's shared
part (energy, mean, options), travelling once per round; each item is one task's own part.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from typing import Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")

#: progress(done, total), called in the caller's thread after each finished task; an exception
#: raised from it (a cancelled job) stops the map: tasks not yet started are dropped.
TaskProgress = Callable[[int, int], None]


class Executor(Protocol):
    def map(
        self, fn: Callable[[T], R], items: Iterable[T], progress: TaskProgress | None = None
    ) -> list[R]:
        """[fn(item) for item in items], in order; exceptions (of tasks and of `progress`)
        propagate."""


class LocalExecutor:
    """In-process executor; `workers` > 1 runs tasks on a thread pool of that size."""

    def __init__(self, workers: int = 1):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers}")
        self.workers = int(workers)

    def map(self, fn, items, progress=None):
        items = list(items)
        if self.workers == 1 or len(items) < 2:
            out = []
            for item in items:
                out.append(fn(item))
                if progress is not None:
                    progress(len(out), len(items))
            return out
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            futures = [pool.submit(fn, item) for item in items]
            try:
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        f.result()  # a task's exception, at once
                    if progress is not None:
                        progress(len(futures) - len(pending), len(futures))
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
            return [f.result() for f in futures]
