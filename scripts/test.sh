#!/usr/bin/env bash
# Installs everything the test suite needs on a fresh machine, then checks and runs it:
# ruff (lint and format), the layer contracts (import-linter), mypy on geo/ and world/, then pytest.
# Debian packages (mosquitto, chromium) via apt-get when missing and we are root. Python packages at
# the exact versions of constraints.txt, into the active Python (CI: a fresh venv).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null
  else
    echo "test.sh: mosquitto is not installed and we are not root (apt-get install mosquitto)" >&2
    exit 1
  fi
fi
# chromium: the operator web view's browser tests (tests/web) drive a real headless one
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "test.sh: chromium is not installed and we are not root: the browser tests will skip (apt-get install chromium)" >&2
  fi
fi

# torch first, pinned: the local CPU wheel. Any other torch requirement pulls a CUDA build.
python -m pip install -q torch==2.13.0
python -m pip install -q -c constraints.txt -e '.[test]'

echo "test.sh: ruff (check, format), import-linter, mypy"
python -m ruff check --quiet .
python -m ruff format --check --quiet .
lint-imports --no-cache >/dev/null || { lint-imports --no-cache; exit 1; }
python -m mypy geo world

set +e
python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" = 5 ]; then
  echo "test.sh: pytest collected no tests; that is a failure" >&2
  exit 1
fi
exit "$rc"
