#!/usr/bin/env bash
# Set up (idempotent) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Test-only system packages, installed as root if missing: Debian's Chromium (tests/test_view.py opens
# the browser view in it) and mono-mcs (tests/test_clients.py compiles the Unity client).
missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v mcs >/dev/null 2>&1 || missing+=(mono-mcs)
if [ "$(id -u)" = 0 ] && [ ${#missing[@]} -gt 0 ]; then
  echo "installing ${missing[*]} for the tests" >&2
  { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 ||
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${missing[@]}" >/dev/null; }; } ||
    echo "warning: could not install ${missing[*]}; the tests that need them will say so" >&2
fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
