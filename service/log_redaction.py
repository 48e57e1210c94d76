"""API keys never reach the logs: uvicorn logs a WebSocket handshake's path with its query, and a
browser's key travels there (`?token=`, `security.websocket_token`). A filter on uvicorn's loggers
replaces the value of every `token` query parameter before a record is written."""

from __future__ import annotations

import logging
import re

_TOKEN = re.compile(r"([?&]token=)[^&\s\"']*")
REDACTED = "<redacted>"
#: The loggers that write request paths: uvicorn's handshake and error lines, its access log.
LOGGERS = ("uvicorn.error", "uvicorn.access", "uvicorn")


def redact_tokens(text: str) -> str:
    """`text` with the value of every `token=` query parameter replaced by `REDACTED`."""
    return _TOKEN.sub(r"\1" + REDACTED, text)


class RedactTokens(logging.Filter):
    """Rewrites a record's message and string arguments with `redact_tokens`."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact_tokens(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact_tokens(a) if isinstance(a, str) else a for a in record.args)
        return True


def install() -> None:
    """Add the filter to `LOGGERS` (once; called when the app is created)."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())
