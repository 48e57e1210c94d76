"""The WebSocket fit stream (`WS /v1/fits/{id}/stream`): a reader and a fitter, side by side.

Why two tasks. uvicorn's WebSocket protocol stops reading the socket after each message until the
application asks for the next one (`receive`), and it answers pings only while it reads. A route
that received one frame, fitted it, replied and only then received the next one left the socket
unread for the whole fit whenever a client had more than one frame in flight (`window` > 1):
neither the client's keepalive pings nor the pongs to the server's were read, and after the ping
timeout either side closed the connection (issue 22: "1011 keepalive ping timeout" after 40 s,
or a close without a frame). So here:

- the reader receives messages as they come (pings and pongs flow whatever the fits do), decodes
  and checks each frame, and queues it, in order;
- the fitter takes the queue in order, fits each frame in a worker thread (`FitSessions.fit`,
  under the session's lock; the event loop never runs a solve) and sends its reply (or the frame's
  error reply), in the order the frames came.

A client may have up to `max_stream_backlog` frames received and not yet fitted; a frame past it
is answered, in its turn, with `{"error", "code": "too_many_frames"}` (the stream stays open),
so the queue's memory is bounded without ever stopping to read.

When the client goes (a close frame, or the connection lost), the disconnect is logged with its
code and reason, the frames still queued are dropped and not fitted (logged as such), and a fit
already running in its worker thread is finished and stored (a solve cannot be interrupted) but
not sent.

When the server shuts down (SIGTERM to `shellpga serve`), `OpenStreams.drain` runs before the
connections are closed: every frame a stream had received by then is fitted, stored and
answered in order; frames that arrive during the drain are answered
`{"error", "code": "shutting_down"}` (not fitted, not stored); then the stream is closed with code
1012 (service restart). A client resumes after the restart from the session's frame count
(`GET /v1/fits/{id}`), which then holds every frame it was answered for, and only those.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from typing import TYPE_CHECKING

import anyio
import numpy as np
from fastapi import WebSocket, WebSocketDisconnect
from shellpga.core import check_markers
from shellpga.core.errors import MarkerError, ShellPGAError
from starlette.concurrency import run_in_threadpool

from .errors import InvalidInput, ServiceError, core_error_status
from .meshes import rows_array

if TYPE_CHECKING:  # deps holds the streams: only the type is needed here
    from .deps import Services

log = logging.getLogger("shellpga.service.fits")

#: Close codes of a client that ended its stream on purpose (logged at INFO, others at WARNING).
NORMAL_CLOSES = (1000, 1001, 1005)
#: The close of a stream drained at shutdown: code 1012 (service restart) and its reason.
SHUTDOWN_CLOSE = (1012, "server shutting down: resume from the session's frame count")
#: The reply to a frame that arrives while the server drains its streams.
SHUTTING_DOWN = {
    "error": "the server is shutting down: this frame was not fitted; after the restart, resume "
    "from the session's frame count",
    "code": "shutting_down",
}


def decode_frame(message: dict, L: int, max_bytes: int) -> np.ndarray:
    """One WebSocket message as an (L, 3) frame; MarkerError / InvalidInput naming the problem."""
    data, text = message.get("bytes"), message.get("text")
    if data is not None:
        if len(data) > max_bytes:
            raise InvalidInput(f"message of {len(data)} bytes; the limit is {max_bytes}")
        if len(data) == L * 3 * 8:
            x = np.frombuffer(data, dtype="<f8").astype(np.float64)
        elif len(data) == L * 3 * 4:
            x = np.frombuffer(data, dtype="<f4").astype(np.float64)
        else:
            raise MarkerError(
                f"binary frame of {len(data)} bytes: {L} markers are {L * 3 * 8} bytes as "
                f"float64 or {L * 3 * 4} as float32 (little-endian, L x 3)"
            )
        return x.reshape(L, 3)
    if text is None:
        raise InvalidInput("empty message")
    if len(text) > max_bytes:
        raise InvalidInput(f"message of {len(text)} characters; the limit is {max_bytes}")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"invalid JSON: {exc.msg}") from None
    if not isinstance(obj, dict) or "markers" not in obj:
        raise InvalidInput('a text frame is a JSON object {"markers": [[x, y, z], ...]}')
    markers = obj["markers"]
    if not isinstance(markers, list):
        raise MarkerError("markers must be a list of [x, y, z] rows")
    if len(markers) != L:
        raise MarkerError(f"a frame must hold {L} markers, got {len(markers)}")
    try:
        x = rows_array(markers, "markers")
    except (TypeError, ValueError):
        raise MarkerError("markers must be numbers, [x, y, z] per marker") from None
    return x


def error_reply(exc: Exception) -> dict:
    """The `{"error", "code"}` reply of a frame that cannot be fitted."""
    if isinstance(exc, ShellPGAError):
        _, code, detail = core_error_status(exc)
        return {"error": detail, "code": code}
    if isinstance(exc, ServiceError):
        return {"error": exc.detail, "code": exc.code}
    log.exception("fit stream: unexpected failure", exc_info=exc)
    return {"error": "internal server error (the server log has the details)", "code": "internal"}


def describe_close(code, reason: str | None) -> str:
    """A disconnect's cause, for the log."""
    text = f"code {code}" + (f", reason {reason!r}" if reason else "")
    if code == 1006:
        text += " (the connection was lost without a close frame: a network failure, a killed "
        text += "client, or a keepalive ping left unanswered)"
    elif code == 1011:
        text += " (an error at the client, e.g. its keepalive ping timed out)"
    return text


class _Stream:
    """The state one WebSocket stream's reader and fitter share."""

    def __init__(self, websocket: WebSocket, services: Services, session_id: str, L: int):
        self.websocket = websocket
        self.sessions = services.fit_sessions
        self.session_id = session_id
        self.L = L
        self.max_bytes = services.settings.max_frame_bytes
        self.backlog = services.settings.max_stream_backlog
        self.queue: deque = deque()  # frames (L, 3) and error replies (dict), in order
        self.ready = anyio.Event()
        self.ended = False  # the reader has seen the end (the disconnect, or a failure)
        self.draining = False  # the server shuts down: fit what came before, refuse the rest
        self.closed: dict | None = None  # the disconnect message
        self.received = self.answered = self.fitted_unsent = 0

    def _put(self, item) -> None:
        self.queue.append(item)
        self.ready.set()

    async def read(self) -> None:
        try:
            while True:
                message = await self.websocket.receive()
                if message["type"] == "websocket.disconnect":
                    self.closed = message
                    return
                self.received += 1
                if self.draining:
                    self._put(dict(SHUTTING_DOWN))
                    continue
                frames = sum(1 for item in self.queue if not isinstance(item, dict))
                if frames >= self.backlog:
                    self._put(
                        {
                            "error": f"{frames} frames of this stream are waiting to be fitted; "
                            f"the limit is {self.backlog}: wait for replies before sending more",
                            "code": "too_many_frames",
                        }
                    )
                    continue
                try:
                    x = decode_frame(message, self.L, self.max_bytes)
                    check_markers(x, self.L)
                    self._put(x)
                except Exception as exc:  # a bad frame: answered in its turn
                    self._put(error_reply(exc))
        finally:
            self.ended = True
            self.ready.set()

    def drain(self) -> None:
        """Answer what was received, refuse what comes next, then end (`OpenStreams.drain`)."""
        self.draining = True
        self.ready.set()

    async def _next(self):
        """The next queued item; None once the client has gone (queued frames are dropped), or
        once a draining stream has answered everything queued."""
        while not self.queue:
            if self.ended or self.draining:
                return None
            self.ready = anyio.Event()
            await self.ready.wait()
        if self.closed is not None:
            return None
        return self.queue.popleft()

    async def _send(self, reply: dict) -> bool:
        try:
            await self.websocket.send_json(reply)
        except (WebSocketDisconnect, RuntimeError, OSError) as exc:
            if self.closed is None:
                log.warning(
                    "fit stream %s: the reply could not be sent, the connection is gone (%s)",
                    self.session_id,
                    type(exc).__name__ + (f": {exc}" if str(exc) else ""),
                )
            return False
        return True

    async def fit(self) -> None:
        while (item := await self._next()) is not None:
            if isinstance(item, dict):
                reply = item
            else:
                try:
                    results = await run_in_threadpool(
                        self.sessions.fit, self.session_id, [item], "websocket"
                    )
                    reply = results[0].model_dump()
                except Exception as exc:
                    reply = error_reply(exc)
                if self.closed is not None:
                    if "error" not in reply:
                        self.fitted_unsent += 1
                    return
            if not await self._send(reply):
                return
            self.answered += 1
            if reply.get("code") == "not_found":  # the session was deleted
                try:
                    await self.websocket.close(code=4404)
                except (RuntimeError, OSError):
                    pass
                return

    def log_end(self) -> None:
        dropped = sum(1 for item in self.queue if not isinstance(item, dict))
        if self.closed is None:
            return
        code, reason = self.closed.get("code"), self.closed.get("reason")
        level = logging.INFO if code in NORMAL_CLOSES else logging.WARNING
        log.log(
            level,
            "fit stream %s: the client disconnected (%s) after %d of %d message(s) answered; "
            "%d queued frame(s) not fitted, %d fitted and stored but not sent",
            self.session_id,
            describe_close(code, reason),
            self.answered,
            self.received,
            dropped,
            self.fitted_unsent,
        )


class OpenStreams:
    """The WebSocket fit streams being served, and their drain when the server shuts down."""

    def __init__(self):
        self._streams: set[_Stream] = set()
        self._changed: anyio.Event | None = None  # made on the event loop, by `drain`
        self.draining = False  # read by gRPC's FitStream too: no new frame once set

    def add(self, stream: _Stream) -> None:
        self._streams.add(stream)
        if self.draining:
            stream.drain()

    def discard(self, stream: _Stream) -> None:
        self._streams.discard(stream)
        if self._changed is not None:
            self._changed.set()

    async def drain(self, grace: float) -> None:
        """Drain every open stream (module docstring) and wait up to `grace` seconds for them to
        end (uvicorn closes those still open then)."""
        self.draining = True
        if self._streams:
            log.info("shutdown: draining %d fit stream(s)", len(self._streams))
        for stream in list(self._streams):
            stream.drain()
        with anyio.move_on_after(grace):
            while self._streams:
                self._changed = anyio.Event()
                await self._changed.wait()
        if self._streams:
            log.warning(
                "shutdown: %d fit stream(s) still fitting after %g s, closed by the server",
                len(self._streams),
                grace,
            )


async def serve_stream(websocket: WebSocket, services: Services, session_id: str, L: int) -> None:
    """Serve an accepted WebSocket stream of the session (L markers) until either side ends it,
    or the server drains it at shutdown."""
    stream = _Stream(websocket, services, session_id, L)
    services.streams.add(stream)
    try:
        async with anyio.create_task_group() as tg:

            async def fitter():
                await stream.fit()
                if stream.draining and stream.closed is None:
                    log.info(
                        "fit stream %s: drained at shutdown, %d of %d message(s) answered",
                        session_id,
                        stream.answered,
                        stream.received,
                    )
                    try:
                        await websocket.close(*SHUTDOWN_CLOSE)
                    except (RuntimeError, OSError):
                        pass
                tg.cancel_scope.cancel()  # the reader too (a deleted session, a lost socket)

            tg.start_soon(fitter)
            await stream.read()
            if stream.closed is not None and stream.queue:
                stream.ready.set()  # the fitter drops what is queued
    finally:
        services.streams.discard(stream)
        stream.log_end()
