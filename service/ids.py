"""Identifier checks at the edge: anything that is not exactly an id is refused before it reaches
the database or the file store (ids never come near a path otherwise).

The path parameters' types (`DatasetRef`, `JobId`, `SessionId`, `ModelRef`) declare in the OpenAPI
document the very patterns the server checks (`check_id`, `registry.resolve`): a value outside
them is a 422 naming the id, a value inside them that names nothing a 404.
"""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import Path

from .errors import InvalidId

#: A random id (datasets, jobs, fit sessions, recordings): 32 lowercase hex digits.
ID_REGEX = "[0-9a-f]{32}"
#: A model id: the model's SHA-256 content digest.
DIGEST_REGEX = "[0-9a-f]{64}"
#: A model name (what a model reference may be instead of its digest).
NAME_REGEX = "[A-Za-z0-9][A-Za-z0-9._-]{0,63}"

_ID = re.compile(ID_REGEX)
_NAME = re.compile(NAME_REGEX)


def pattern(regex: str) -> str:
    """The OpenAPI (JSON Schema, ECMA-262, unanchored) form of a regex matched in full."""
    return f"^(?:{regex})$"


def _param(regex: str, description: str):
    # Documented only: the check is check_id's / resolve's, whose 422 names the id and the rule.
    return Path(description=description, json_schema_extra={"pattern": pattern(regex)})


DatasetRef = Annotated[
    str,
    _param(
        f"{ID_REGEX}|{NAME_REGEX}",
        "A dataset id (32 lowercase hex digits) or the name of exactly one dataset (letters, "
        "digits, '.', '_', '-'; at most 64), e.g. the demo's tubes, 'demo-tubes'",
    ),
]
JobId = Annotated[str, _param(ID_REGEX, "A job id: 32 lowercase hex digits")]
SessionId = Annotated[str, _param(ID_REGEX, "A fit session id: 32 lowercase hex digits")]
ModelRef = Annotated[
    str,
    _param(
        f"{DIGEST_REGEX}|{NAME_REGEX}",
        "A model id (64 lowercase hex digits, the content digest) or the name of exactly one "
        "model (letters, digits, '.', '_', '-'; at most 64)",
    ),
]


def check_id(value: str, what: str) -> str:
    """`value` if it is a random id (32 lowercase hex digits); InvalidId (422) otherwise."""
    if not _ID.fullmatch(value):
        raise InvalidId(f"invalid {what} id {value[:80]!r}: expected 32 lowercase hex digits")
    return value


def is_id(value: str) -> bool:
    """Whether `value` is a random id (32 lowercase hex digits)."""
    return bool(_ID.fullmatch(value))


def check_name(value: str, what: str) -> str:
    """`value` if it is an id or a name (`NAME_REGEX`); InvalidId (422) otherwise."""
    if not (_ID.fullmatch(value) or _NAME.fullmatch(value)):
        raise InvalidId(
            f"invalid {what} id {value[:80]!r}: expected 32 lowercase hex digits (the id) or a "
            f"{what} name (letters, digits, '.', '_', '-')"
        )
    return value
