#!/usr/bin/env bash
# Sets up the environment and runs the whole test suite (slow cases included).
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m "not slow"` for the quick subset.
# Two pytest-xdist workers (SHELLPGA_TEST_WORKERS; 0 runs in this process): a test file runs on
# one worker, the service and the client tests each on one (they share session servers), the
# longest units first (tests/conftest.py orders them; xdist's reordering by size is off).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
bash scripts/install_browser.sh  # Chromium for the viewer's browser tests
export JAX_PLATFORMS=cpu
export SHELLPGA_JAX_CACHE="${SHELLPGA_JAX_CACHE:-$PWD/.jax_cache}"
exec .venv/bin/python -m pytest -n "${SHELLPGA_TEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder "$@"
