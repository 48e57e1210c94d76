#!/usr/bin/env bash
# The static checks CI runs before the tests (.ci/run): ruff's lint rules, ruff's formatting
# (checked, nothing rewritten) and the import contracts of pyproject.toml's [tool.importlinter]
# (the layers core <- api <- service, core <- cli, the client standing alone). Fails on the first
# that fails. Expects .venv (scripts/bootstrap.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# The client is its own distribution (clients/python), not installed in .venv: on the path for
# import-linter to find `shellpga_client`.
PYTHONPATH="$PWD/clients/python${PYTHONPATH:+:$PYTHONPATH}" .venv/bin/lint-imports --no-cache
