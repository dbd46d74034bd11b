#!/usr/bin/env bash
# The locator service; config in deploy/config/locator.toml, flags pass through
# (e.g. --connect tcp/127.0.0.1:7448 --set method=eq4 --set calibration_file=cal.json).
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.locator --config deploy/config/locator.toml "$@"
