#!/usr/bin/env bash
# The README's test command: creates (or reuses) a venv, installs acoustrap with its test
# extras from this checkout, checks ruff, and runs the whole test suite (unit and
# multi-process integration tests). Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${ACOUSTRAP_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -e ".[test]"
echo "== ruff"
"$VENV/bin/ruff" check .
echo "== pytest"
"$VENV/bin/python" -m pytest -q "$@"
