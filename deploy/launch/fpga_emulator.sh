#!/usr/bin/env bash
# The FPGA emulator on the simulated CAN bus (start can_server.sh first). Flags pass through,
# e.g. --set bus.port=54701 --set faults.drop_rate=0.001 --set 'faults.dead_boards="2"'.
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.fpga_emulator "$@"
