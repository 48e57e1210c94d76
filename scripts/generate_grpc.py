"""Generates the Python gRPC stubs of `api/shellpga.proto` (messages, services and .pyi types).

The stubs are committed in two places, one per consumer:
  - `api/grpc_stubs/` (the package `shellpga.api.grpc_stubs`), imported by the server;
  - `clients/python/shellpga_client/_proto/`, imported by the standalone client package (which
    must not depend on `shellpga` itself).
protoc writes `import shellpga_pb2` into the service module, which only works with the output
folder on sys.path; it is rewritten to a relative import so that both copies work as packages.
`tests/test_grpc_stubs.py` regenerates into a temporary folder and fails when the committed
copies differ, so run this after every change to the proto:

    .venv/bin/python scripts/generate_grpc.py
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO = ROOT / "api" / "shellpga.proto"
TARGETS = (
    ROOT / "api" / "grpc_stubs",
    ROOT / "clients" / "python" / "shellpga_client" / "_proto",
)
INIT_TEXT = '"""Generated gRPC stubs of api/shellpga.proto (scripts/generate_grpc.py)."""\n'
GENERATED = ("shellpga_pb2.py", "shellpga_pb2.pyi", "shellpga_pb2_grpc.py")

_ABSOLUTE_IMPORT = re.compile(r"^import shellpga_pb2 as ", re.MULTILINE)


def _run_protoc(out_dir: Path) -> None:
    """Runs grpc_tools.protoc on the proto, writing the three generated files into `out_dir`."""
    import grpc_tools
    from grpc_tools import protoc

    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO.parent}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        str(PROTO),
    ]
    code = protoc.main(args)
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}")


def generated_files() -> dict[str, str]:
    """The stubs' texts by file name, as they should be committed (relative import included)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        _run_protoc(out)
        files = {name: (out / name).read_text() for name in GENERATED}
    grpc_text = files["shellpga_pb2_grpc.py"]
    fixed, count = _ABSOLUTE_IMPORT.subn("from . import shellpga_pb2 as ", grpc_text)
    if count != 1:
        raise RuntimeError("the generated service module's `import shellpga_pb2` was not found")
    files["shellpga_pb2_grpc.py"] = fixed
    files["__init__.py"] = INIT_TEXT
    return files


def write(targets: tuple[Path, ...] = TARGETS) -> list[Path]:
    """Writes the stubs into every target folder; returns the files written."""
    files = generated_files()
    written = []
    for target in targets:
        target.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            path = target / name
            path.write_text(text)
            written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    """Command line: writes the stubs into the default targets, or into `--out` folders."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, action="append", help="output folder (repeatable)")
    args = parser.parse_args(argv)
    targets = tuple(args.out) if args.out else TARGETS
    for path in write(targets):
        print(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
