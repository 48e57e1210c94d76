"""Fit streams over the WebSocket `/v1/fits/{id}/stream`: frames out, `FrameFit`s back, in order.

A frame of the session's L markers goes as binary little-endian float64 (L x 3, exact); a frame
of another shape goes as JSON so that the server's answer names the problem. Each frame gets one
reply: a fitted frame, or `{"error", "code"}`, raised here as the typed exception (the stream is
then closed; frames already answered stay stored on the server).

`window` frames may be in flight before a reply is read: 1 (the default) sends each frame after
the previous reply (lowest latency for a live source); more keeps the server busy while the
client encodes and the network carries (a recording already in memory).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from .errors import (
    Forbidden,
    InvalidInput,
    NotFound,
    ShellPGAError,
    Timeout,
    Unauthorized,
    Unavailable,
    error_class,
    from_frame_error,
)
from .results import FrameFit


def ws_url(base_url: str, session_id: str, token: str | None = None) -> str:
    """The stream's ws:// (wss:// for https) URL; `token` as ?token= (header-less clients)."""
    base = base_url.rstrip("/")
    if base.startswith("https://"):
        base = "wss://" + base[len("https://") :]
    elif base.startswith("http://"):
        base = "ws://" + base[len("http://") :]
    url = f"{base}/v1/fits/{session_id}/stream"
    return url + (f"?token={token}" if token else "")


def encode_frame(x: Any, L: int) -> bytes | str:
    """Binary float64 for an (L, 3) frame, else JSON (the server then names what is wrong)."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (L, 3):
        return np.ascontiguousarray(a, dtype="<f8").tobytes()
    return json.dumps({"markers": a.tolist()})


def decode_reply(message: str | bytes) -> FrameFit:
    """A reply as a `FrameFit`, or the typed exception of an error reply."""
    try:
        body = json.loads(message)
    except (TypeError, ValueError):
        raise ShellPGAError(f"unreadable reply from the server: {str(message)[:200]!r}") from None
    if isinstance(body, dict) and "error" in body:
        raise from_frame_error(body)
    return FrameFit.from_json(body)


def handshake_error(exc: Exception, authorized: bool) -> ShellPGAError:
    """The typed exception of a refused WebSocket handshake. The server refuses a key at the
    handshake with HTTP 403 whatever the reason; `authorized` (the session was readable over
    REST with the same key just before) tells a missing scope from a missing key."""
    if isinstance(exc, InvalidStatus):
        status = exc.response.status_code
        body = bytes(exc.response.body or b"").decode("utf-8", "replace")
        if status == 403:
            cls = Forbidden if authorized else Unauthorized
            why = "the key lacks the fit scope" if authorized else "missing or unknown key"
            return cls(
                f"the server refused the fit stream (HTTP 403: {why})",
                code=cls.__name__.lower(),
                status=403,
            )
        return error_class(status)(
            body.strip()[:500] or f"HTTP {status} at the WebSocket handshake", status=status
        )
    return Unavailable(f"WebSocket handshake failed: {exc}", code="unavailable")


def closed_error(exc: ConnectionClosed) -> ShellPGAError:
    """The typed exception of a stream the server closed before answering every frame."""
    rcvd = exc.rcvd
    code, reason = (rcvd.code, rcvd.reason) if rcvd is not None else (None, "")
    if code == 4404:
        return NotFound(reason or "the fit session is gone", code="not_found")
    if code == 4422:
        return InvalidInput(reason or "the fit session cannot be streamed", code="invalid_input")
    if code == 1008:
        return Forbidden(reason or "the server refused the stream", code="forbidden")
    return Unavailable(
        f"the server closed the stream ({code} {reason})".strip(), code="unavailable"
    )


def stream_frames(
    url: str,
    headers: dict[str, str],
    frames: Iterable[Any],
    markers: int,
    window: int = 1,
    open_timeout: float = 30.0,
    reply_timeout: float | None = 300.0,
    authorized: bool = True,
    ping_interval: float | None = 20.0,
    ping_timeout: float | None = 20.0,
) -> Iterator[FrameFit]:
    """Send `frames` over one WebSocket and yield each reply as a `FrameFit`, in order.
    `ping_interval`, `ping_timeout`: the keepalive (websockets' own; None turns it off)."""
    from websockets.sync.client import connect

    if window < 1:
        raise ValueError("window must be >= 1")
    try:
        ws = connect(
            url,
            additional_headers=headers,
            max_size=None,
            open_timeout=open_timeout,
            ping_interval=ping_interval,
            ping_timeout=ping_timeout,
        )
    except (InvalidHandshake, OSError, TimeoutError) as exc:
        raise handshake_error(exc, authorized) from None
    with ws:
        source = iter(frames)
        pending, exhausted = 0, False
        try:
            while True:
                while not exhausted and pending < window:
                    try:
                        x = next(source)
                    except StopIteration:
                        exhausted = True
                        break
                    ws.send(encode_frame(x, markers))
                    pending += 1
                if pending == 0:
                    return
                try:
                    message = ws.recv(timeout=reply_timeout)
                except TimeoutError:
                    raise Timeout(f"no reply from the server within {reply_timeout} s") from None
                pending -= 1
                yield decode_reply(message)
        except ConnectionClosed as exc:
            raise closed_error(exc) from None


async def _aiter(frames: Iterable[Any] | AsyncIterable[Any]) -> AsyncIterator[Any]:
    if hasattr(frames, "__aiter__"):
        async for x in frames:  # type: ignore[union-attr]
            yield x
    else:
        for x in frames:  # type: ignore[union-attr]
            yield x


async def astream_frames(
    url: str,
    headers: dict[str, str],
    frames: Iterable[Any] | AsyncIterable[Any],
    markers: int,
    window: int = 1,
    open_timeout: float = 30.0,
    reply_timeout: float | None = 300.0,
    authorized: bool = True,
    ping_interval: float | None = 20.0,
    ping_timeout: float | None = 20.0,
) -> AsyncIterator[FrameFit]:
    """`stream_frames` on asyncio: frames from a sync or async iterable."""
    from websockets.asyncio.client import connect

    if window < 1:
        raise ValueError("window must be >= 1")
    try:
        ws = await connect(
            url,
            additional_headers=headers,
            max_size=None,
            open_timeout=open_timeout,
            ping_interval=ping_interval,
            ping_timeout=ping_timeout,
        )
    except (InvalidHandshake, OSError, TimeoutError) as exc:
        raise handshake_error(exc, authorized) from None
    async with ws:
        source = _aiter(frames)
        pending, exhausted = 0, False
        try:
            while True:
                while not exhausted and pending < window:
                    try:
                        x = await anext(source)
                    except StopAsyncIteration:
                        exhausted = True
                        break
                    await ws.send(encode_frame(x, markers))
                    pending += 1
                if pending == 0:
                    return
                try:
                    message = await asyncio.wait_for(ws.recv(), reply_timeout)
                except TimeoutError:
                    raise Timeout(f"no reply from the server within {reply_timeout} s") from None
                pending -= 1
                yield decode_reply(message)
        except ConnectionClosed as exc:
            raise closed_error(exc) from None
