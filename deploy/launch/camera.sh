#!/usr/bin/env bash
# One camera service: camera.sh H|V [flags]; config in deploy/config/camera.toml, flags
# pass through (e.g. camera.sh H --connect tcp/127.0.0.1:7448 --set mode=paper
# --set source=files --set files.path=recordings/H).
source "$(dirname "$0")/_env.sh"
CAM="${1:-}"
case "$CAM" in
  H|V) shift ;;
  *) echo "usage: $0 H|V [service flags]" >&2; exit 2 ;;
esac
exec "$PY" -m services.camera --camera "$CAM" --config deploy/config/camera.toml "$@"
