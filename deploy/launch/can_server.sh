#!/usr/bin/env bash
# The simulated rig's CAN bus: python-can-remote's server on a virtual channel, loopback only.
# Gateway and FPGA emulator connect to ws://127.0.0.1:$ACOUSTRAP_CAN_PORT/ (their bus.port).
# ACOUSTRAP_CAN_PORT (default 54701) and ACOUSTRAP_CAN_CHANNEL (default acoustrap) select the
# port and the virtual channel; extra flags pass through. -H 127.0.0.1 comes last so that it
# always wins: the server binds every address by default.
source "$(dirname "$0")/_env.sh"
CH="${ACOUSTRAP_CAN_CHANNEL:-acoustrap}"; PORT="${ACOUSTRAP_CAN_PORT:-54701}"
exec "$PY" -m can_remote -i virtual -c "$CH" -p "$PORT" "$@" -H 127.0.0.1
