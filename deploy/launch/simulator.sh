#!/usr/bin/env bash
# The simulator (digital twin: particle physics, both cameras, hydrophone stage). Flags pass
# through, e.g. --connect tcp/127.0.0.1:7448 --set scenario=deploy/scenarios/pdms700.toml
# --set drop_on_start=true --scenario-set seed=3
source "$(dirname "$0")/_env.sh"
exec "$PY" -m services.simulator "$@"
