#!/usr/bin/env bash
# The CAN gateway (holograms → FPGA boards); config in deploy/config/gateway.toml. Flags pass through, e.g.
#   --connect tcp/127.0.0.1:7447 --set bus.port=54701 --set watchdog.action=off
# Real hardware: --set bus.interface=socketcan --set bus.channel=can0 (bit rates from the rig).
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.gateway --config deploy/config/gateway.toml "$@"
