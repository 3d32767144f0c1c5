#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite, slow end-to-end tests included.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
ruff check xavatar tests benchmarks
# the viewer's browser test needs Debian's chromium (root, or passwordless sudo, to install it)
if ! command -v chromium >/dev/null; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo -n"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium
fi
# the headless-browser test runs on its own: under two busy xdist workers Chromium's software
# WebGL can take minutes to settle
python -m pytest -n 2 -m "not browser" "$@"
status=0
python -m pytest -m browser "$@" || status=$?
[ "$status" -eq 0 ] || [ "$status" -eq 5 ]  # 5: a selection without the browser test
