#!/usr/bin/env bash
# The rig's Zenoh router (loopback, gossip on, multicast off). Extra flags pass through,
# e.g. --listen tcp/127.0.0.1:7448 --rig deploy/rig/paper.toml
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.router "$@"
