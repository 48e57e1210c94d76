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
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        """[fn(item) for item in items], in order; exceptions propagate."""


class LocalExecutor:
    """In-process executor; `workers` > 1 runs tasks on a thread pool of that size."""

    def __init__(self, workers: int = 1):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers}")
        self.workers = int(workers)

    def map(self, fn, items):
        items = list(items)
        if self.workers == 1 or len(items) < 2:
            return [fn(item) for item in items]
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            return list(pool.map(fn, items))
