#!/usr/bin/env bash
# Set up (idempotent) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The browser-view tests (tests/test_view.py) open the page in Debian's Chromium; install it as root if missing.
if [ "$(id -u)" = 0 ] && ! command -v chromium >/dev/null 2>&1; then
  echo "installing chromium for tests/test_view.py" >&2
  { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 ||
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }; } ||
    echo "warning: could not install chromium; tests/test_view.py will say so" >&2
fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
