#!/usr/bin/env bash
# The trapping controller; config in deploy/config/controller.toml, flags pass through
# (e.g. --connect tcp/127.0.0.1:7448 --set strategy=paper --set max_attempts=5).
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.controller --config deploy/config/controller.toml "$@"
