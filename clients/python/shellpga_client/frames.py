"""`FrameStream`: the iterator a fit stream returns (over WebSocket or gRPC), with its session."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Iterator

import numpy as np

from .results import FrameFit


class FrameStream:
    """Fitted frames, in the order the frames were sent; `session_id` names the session (also
    retrievable over REST). Iterate it once; `close()` (or leaving a `with` block) ends the
    stream early, the frames answered so far staying stored on the server."""

    def __init__(
        self,
        session_id: str | None,
        results: Iterator[FrameFit],
        close: Callable[[], None] | None = None,
    ):
        self.session_id = session_id
        self._results = results
        self._close = close

    def __iter__(self) -> FrameStream:
        return self

    def __next__(self) -> FrameFit:
        return next(self._results)

    def collect(self) -> list[FrameFit]:
        """Every remaining result, as a list."""
        return list(self)

    def close(self) -> None:
        closer = getattr(self._results, "close", None)
        if closer is not None:
            closer()
        if self._close is not None:
            self._close()

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncFrameStream:
    """`FrameStream` for `async for`."""

    def __init__(self, session_id: str | None, results: AsyncIterator[FrameFit]):
        self.session_id = session_id
        self._results = results

    def __aiter__(self) -> AsyncFrameStream:
        return self

    async def __anext__(self) -> FrameFit:
        return await anext(self._results)

    async def collect(self) -> list[FrameFit]:
        return [f async for f in self]

    async def aclose(self) -> None:
        closer = getattr(self._results, "aclose", None)
        if closer is not None:
            await closer()

    async def __aenter__(self) -> AsyncFrameStream:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()


def alphas(results: list[FrameFit]) -> np.ndarray:
    """The alphas of fitted frames as one (F, 2J) array."""
    return np.stack([r.alpha for r in results]) if results else np.zeros((0, 0))
