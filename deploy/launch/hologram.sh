#!/usr/bin/env bash
# The hologram service (trap commands → phase-only holograms); flags pass through
# (e.g. --connect tcp/127.0.0.1:7448 --set bits=6).
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.hologram "$@"
