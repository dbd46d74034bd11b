#!/usr/bin/env bash
# The README's test command: creates (or reuses) a venv with exactly the versions of
# requirements.lock (tools/venv.sh), checks ruff, and runs the whole test suite (unit and
# multi-process integration tests, the README's demo command among them). Exits non-zero on
# any failure. Arguments go to pytest, e.g. bash tools/test.sh tests/test_messages.py
# Two pytest-xdist workers share the machine (tests/conftest.py keeps the tests that trap in a
# whole simulated rig on one worker, one at a time); ACOUSTRAP_TEST_WORKERS=0 runs serially.
set -euo pipefail
cd "$(dirname "$0")/.."
source tools/venv.sh
echo "== ruff"
"$VENV/bin/ruff" check .
echo "== pytest"
WORKERS="${ACOUSTRAP_TEST_WORKERS:-2}"
XDIST=()
if [ "$WORKERS" != "0" ]; then XDIST=(-n "$WORKERS" --dist loadgroup); fi
"$VENV/bin/python" -m pytest -q --durations=15 ${XDIST[@]+"${XDIST[@]}"} "$@"
