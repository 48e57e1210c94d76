#!/usr/bin/env bash
# Debian's Chromium for the viewer's browser tests (tests/service_tests/test_viewer.py, through
# Playwright; Playwright's own browser download is not used). Installs it with apt-get when it is
# missing and this user may; otherwise says so and leaves it (those tests then skip, saying why).
set -uo pipefail
if [ -x /usr/bin/chromium ] || command -v chromium >/dev/null 2>&1; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "note: no Chromium and no apt-get: the browser tests will skip" >&2
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
  else
    echo "note: no Chromium, and installing it needs root (apt-get install chromium): the browser tests will skip" >&2
    exit 0
  fi
fi
echo "installing Chromium (apt-get install chromium) for the browser tests" >&2
if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null; }; then
  echo "note: apt-get could not install chromium: the browser tests will skip" >&2
fi
exit 0
