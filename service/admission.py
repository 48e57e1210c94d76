"""Admission of solves: a bounded queue in front of the cores, so overload is refused, not queued.

A projection, an edit or a reconstruction is seconds of solver work on the server's cores. Left to
the thread pool, requests past what the cores keep up with wait in an unbounded queue and every
client times out together. `SolveAdmission` lets `running` solves run at once and `waiting` more
wait for a slot; a request past both is refused at once with `Overloaded` (503, code overloaded,
`Retry-After` the expected wait in whole seconds: the recent mean solve time times the queue
ahead, over the slots). gRPC answers it UNAVAILABLE, which its clients retry.

The bound is the settings' `max_running_solves` (default: the machine's cores) and
`max_waiting_solves` (default: twice that). Fit streams are not admitted here: each session has
its own worker and backlog bound (`max_stream_backlog`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import Overloaded

#: Weight of the newest solve in the running mean of solve times.
_SMOOTHING = 0.2


class SolveAdmission:
    """At most `running` solves at once and `waiting` more queued for a slot. `hold_seconds`
    (test only) keeps every slot that long before its solve starts."""

    def __init__(self, running: int, waiting: int, hold_seconds: float = 0.0):
        if running < 1 or waiting < 0:
            raise ValueError("running must be >= 1 and waiting >= 0")
        self.running = running
        self.waiting = waiting
        self.hold_seconds = hold_seconds
        self._slots = threading.Semaphore(running)
        self._lock = threading.Lock()
        self._admitted = 0  # running + waiting
        self._mean_seconds = 1.0
        self.refused = 0

    @property
    def admitted(self) -> int:
        """Solves running or waiting for a slot now."""
        return self._admitted

    def retry_after(self) -> int:
        """Whole seconds until a slot is expected to free up for one more request (at least 1)."""
        ahead = max(self._admitted - self.running + 1, 1)
        return max(1, math.ceil(self._mean_seconds * ahead / self.running))

    @contextmanager
    def admit(self, what: str) -> Iterator[None]:
        """Run the body in a slot, waiting for one if the queue has room; `Overloaded` if not.
        Blocking: call it from a worker thread, never on the event loop."""
        with self._lock:
            if self._admitted >= self.running + self.waiting:
                self.refused += 1
                wait = self.retry_after()
                raise Overloaded(
                    f"the server is at capacity: {self.running} solves running and "
                    f"{self.waiting} waiting (SHELLPGA_MAX_RUNNING_SOLVES, "
                    f"SHELLPGA_MAX_WAITING_SOLVES); {what} was not started: retry in {wait} s",
                    retry_after=wait,
                )
            self._admitted += 1
        try:
            with self._slots:
                t0 = time.perf_counter()
                try:
                    if self.hold_seconds:
                        time.sleep(self.hold_seconds)
                    yield
                finally:
                    seconds = time.perf_counter() - t0
                    with self._lock:
                        self._mean_seconds += _SMOOTHING * (seconds - self._mean_seconds)
        finally:
            with self._lock:
                self._admitted -= 1
