"""Identifier checks at the edge: anything that is not exactly an id is refused before it reaches
the database or the file store (ids never come near a path otherwise)."""

from __future__ import annotations

import re

from .errors import InvalidId

_ID = re.compile(r"[0-9a-f]{32}")


def check_id(value: str, what: str) -> str:
    """`value` if it is a random id (32 lowercase hex digits); InvalidId (422) otherwise."""
    if not _ID.fullmatch(value):
        raise InvalidId(f"invalid {what} id {value[:80]!r}: expected 32 lowercase hex digits")
    return value
