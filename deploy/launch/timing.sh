#!/usr/bin/env bash
# The timing service; config in deploy/config/timing.toml, flags pass through
# (e.g. --connect tcp/127.0.0.1:7448 --set window_s=10).
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.timing --config deploy/config/timing.toml "$@"
