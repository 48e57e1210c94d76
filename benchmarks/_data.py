"""Where the benchmarks find their meshes: ../shared/data beside the repository.

The data is third-party and never copied into the repository. Without it a benchmark cannot run:
`data_dir()` and `data_file()` exit with a message saying what is missing.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: ../shared/data, relative to the repository root (benchmarks/ -> repository -> its parent).
DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def data_dir() -> Path:
    """The shared data folder; exits with a clear message when it is absent."""
    if not DATA_DIR.is_dir():
        sys.exit(
            f"benchmark data not found: {DATA_DIR} does not exist. The benchmarks read the "
            "shared meshes from ../shared/data beside the repository; put them there."
        )
    return DATA_DIR


def data_file(relpath: str | os.PathLike) -> Path:
    """`relpath` under the shared data folder; exits with a clear message when it is absent."""
    path = data_dir() / relpath
    if not path.exists():
        sys.exit(f"benchmark data not found: {path} does not exist (under {DATA_DIR})")
    return path
