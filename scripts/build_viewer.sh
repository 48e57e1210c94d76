#!/usr/bin/env bash
# Builds the web viewer (viewer/: three.js from npm, bundled by esbuild) into
# service/viewer_static, the generated folder `shellpga serve` serves at /viewer. Skipped when
# that output is newer than every source and the lockfile (a re-run costs nothing), and, with a
# note, when npm is missing: the server then still runs and /viewer says how to build it.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=service/viewer_static/index.html
if ! command -v npm >/dev/null 2>&1; then
  echo "note: npm not found: the web viewer is not built (/viewer says so); install Node.js and npm, then re-run scripts/bootstrap.sh" >&2
  exit 0
fi
if [ -f "$OUT" ] && [ -d viewer/node_modules ] \
   && [ -z "$(find viewer -path viewer/node_modules -prune -o -type f -newer "$OUT" -print -quit)" ]; then
  exit 0  # up to date
fi
if [ ! -d viewer/node_modules ] || [ viewer/package-lock.json -nt viewer/node_modules/.package-lock.json ]; then
  (cd viewer && npm ci --no-audit --no-fund --loglevel=error)
fi
(cd viewer && npm run --silent build)
