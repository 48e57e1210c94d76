"""Progress of a job for people and programs: a tqdm bar when tqdm is installed, a callback, or
nothing; and the incremental parser of the job's Server-Sent Events stream."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from .results import Job

#: `progress=` of the waiting calls: True (a bar if tqdm is installed), False/None, or a callable
#: receiving every `Job` state seen (stage, progress in [0, 1]).
ProgressArg = bool | Callable[[Job], Any] | None


class Progress:
    """Reports a job's states to a tqdm bar and/or a callback; `close()` when done."""

    def __init__(self, progress: ProgressArg, description: str = "job"):
        self.callback = progress if callable(progress) else None
        self.bar = None
        if progress is True:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                fmt = "{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]"
                self.bar = tqdm(total=1000, desc=description, bar_format=fmt, leave=False)
        self.last: Job | None = None

    def update(self, job: Job) -> None:
        self.last = job
        if self.callback is not None:
            self.callback(job)
        if self.bar is not None:
            self.bar.set_description(job.stage or job.state, refresh=False)
            target = int(round(1000 * min(max(job.progress, 0.0), 1.0)))
            if target > self.bar.n:
                self.bar.update(target - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class EventParser:
    """Server-Sent Events, one line at a time: `feed(line)` returns (event, data as JSON) when a
    blank line completes an event, else None; comments (keep-alives) are skipped."""

    def __init__(self) -> None:
        self.event: str | None = None
        self.data: list[str] = []

    def feed(self, line: str) -> tuple[str, Any] | None:
        line = line.rstrip("\r\n")
        if line.startswith(":"):
            return None
        if line == "":
            out = None
            if self.data:
                out = (self.event or "message", json.loads("\n".join(self.data)))
            self.event, self.data = None, []
            return out
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            self.event = value
        elif name == "data":
            self.data.append(value)
        return None


def job_of_event(event: tuple[str, Any] | None) -> tuple[Job, bool] | None:
    """(the job, whether the stream ended) of a parsed event; None for other events."""
    if event is None or not isinstance(event[1], dict) or "state" not in event[1]:
        return None
    job = Job.from_json(event[1])
    return job, event[0] == "end" or job.done
