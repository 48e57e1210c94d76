"""Request body size limit (413), for every HTTP route: uploads, JSON bodies, frame batches.

A declared Content-Length over the limit is answered 413 before the body is read (the body is
drained first, up to `drain_bytes`, so ordinary clients read the answer rather than a reset
connection); a chunked body is counted as it arrives and refused once it passes the limit.
WebSocket message sizes are limited by the server (`ws_max_size`, from `max_frame_bytes`).
"""

from __future__ import annotations

from fastapi import HTTPException

from .errors import problem

MiB = 1 << 20


def _message(size: int | None, limit: int) -> str:
    got = f"{size} bytes" if size is not None else "more"
    return f"request body too large: {got}, the limit is {limit} bytes (SHELLPGA_MAX_UPLOAD_BYTES)"


class BodyLimitMiddleware:
    def __init__(self, app, max_bytes: int, drain_bytes: int = 64 * MiB):
        self.app = app
        self.max_bytes = max_bytes
        self.drain_bytes = drain_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = None
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = None
                break
        if length is not None and length > self.max_bytes:
            if length <= self.drain_bytes:
                more = True
                while more:
                    message = await receive()
                    if message["type"] != "http.request":
                        break
                    more = message.get("more_body", False)
            response = problem(413, _message(length, self.max_bytes), "payload_too_large")
            response.headers["Connection"] = "close"
            return await response(scope, receive, send)

        total = 0
        limit = self.max_bytes

        async def limited_receive():
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > limit:
                    raise HTTPException(413, _message(None, limit))
            return message

        await self.app(scope, limited_receive, send)
