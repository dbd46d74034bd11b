#!/usr/bin/env bash
# The README's demo command: creates (or reuses) .venv, installs acoustrap from this
# checkout, and runs the whole loop on loopback with the simulated rig (python -m tools.demo).
# Flags pass through, e.g. --scenario deploy/scenarios/pdms700.toml
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${ACOUSTRAP_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -e . >/dev/null
exec "$VENV/bin/python" -m tools.demo "$@"
