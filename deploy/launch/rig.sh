#!/usr/bin/env bash
# One machine's processes of the rig, started together, watched, and stopped together.
#
#   deploy/launch/rig.sh --role host|camera|array|all [--sim] [--config-dir DIR] [options]
#
# Roles (docs/deployment.md): host = router, timing, locator, controller (--sim: + simulator);
# camera = camera H and V; array = hologram, gateway (--sim: + CAN server and FPGA emulator);
# all = every one of them on this machine (the simulated rig on loopback with --sim).
#
# Each process starts from its launch script in deploy/launch/ (flags pass through); rig.sh
# then waits for every liveliness token (python -m tools.ctl wait-alive), restarts a process
# that dies (at most --max-restarts times each, 1 s apart, logged) and on Ctrl-C / SIGTERM
# stops them all in reverse order (SIGTERM, SIGKILL after 10 s), by PID. Everything goes to
# one place: LOG_DIR/rig.log, each process's lines prefixed with its name, rig.sh's own
# events also on stdout. Each process runs in a session of its own, so a Ctrl-C reaches rig.sh
# only (which then stops them in order); should rig.sh itself be SIGKILLed, they keep running
# (their PIDs are in rig.log; under systemd the unit's cgroup ends them).
#
# Options:
#   --config-dir DIR   service configs DIR/<service>.toml (camera-H.toml before camera.toml),
#                      DIR/rig.toml for --rig, DIR/zenoh.json5 for every client (e.g. a copy of
#                      deploy/multihost/host.json5), DIR/router.json5 for the router; what is
#                      missing keeps the launch script's default (deploy/config/, loopback)
#   --endpoint EP      router endpoint (default tcp/127.0.0.1:7447 unless DIR/zenoh.json5)
#   --can-port N       CAN server port with --sim (default 54701; always bound to 127.0.0.1)
#   --scenario FILE    simulator scenario with --sim (default: the simulator's)
#   --log-dir DIR      where rig.log goes (default $ACOUSTRAP_LOG_DIR or out/log)
#   --max-restarts N   restarts per process before giving up on it (default 3)
#   --alive-timeout-s T  how long to wait for the tokens (default 90)
#   --ready-file FILE  write "ready" there once every process is up (for scripts and tests)
# Exit: 0 after a clean stop, 1 when a process could not be kept up, 2 on a bad command line.
set -u
source "$(dirname "$0")/_env.sh"   # cd to the repository, $PY
LAUNCH="$ACOUSTRAP_ROOT/deploy/launch"

usage() { sed -n '2,/^set -u/{/^#/p}' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
die() { echo "rig.sh: $*" >&2; exit 2; }

ROLE="" SIM=0 CONFIG_DIR="" ENDPOINT="" CAN_PORT=54701 SCENARIO="" MAX_RESTARTS=3
LOG_DIR="${ACOUSTRAP_LOG_DIR:-$ACOUSTRAP_ROOT/out/log}" ALIVE_TIMEOUT=90 READY_FILE=""
while [ $# -gt 0 ]; do
  case "$1" in
    --role) ROLE="${2:-}"; shift 2 || usage ;;
    --sim) SIM=1; shift ;;
    --config-dir) CONFIG_DIR="${2:-}"; shift 2 || usage ;;
    --endpoint) ENDPOINT="${2:-}"; shift 2 || usage ;;
    --can-port) CAN_PORT="${2:-}"; shift 2 || usage ;;
    --scenario) SCENARIO="${2:-}"; shift 2 || usage ;;
    --log-dir) LOG_DIR="${2:-}"; shift 2 || usage ;;
    --max-restarts) MAX_RESTARTS="${2:-}"; shift 2 || usage ;;
    --alive-timeout-s) ALIVE_TIMEOUT="${2:-}"; shift 2 || usage ;;
    --ready-file) READY_FILE="${2:-}"; shift 2 || usage ;;
    -h|--help) usage ;;
    *) die "unknown option '$1' (see --help)" ;;
  esac
done
case "$ROLE" in host|camera|array|all) ;; *) die "--role = '$ROLE': one of host, camera, array, all" ;; esac
[[ "$CAN_PORT" =~ ^[0-9]+$ ]] && [ "$CAN_PORT" -ge 1 ] && [ "$CAN_PORT" -le 65535 ] \
  || die "--can-port = '$CAN_PORT': a TCP port number"
[[ "$MAX_RESTARTS" =~ ^[0-9]+$ ]] || die "--max-restarts = '$MAX_RESTARTS': a whole number"
[[ "$ALIVE_TIMEOUT" =~ ^[0-9]+([.][0-9]+)?$ ]] || die "--alive-timeout-s = '$ALIVE_TIMEOUT': seconds"
if [ -n "$CONFIG_DIR" ]; then
  [ -d "$CONFIG_DIR" ] || die "--config-dir = '$CONFIG_DIR': not a directory"
  CONFIG_DIR="$(cd "$CONFIG_DIR" && pwd)"
fi
if [ -n "$SCENARIO" ]; then
  [ -f "$SCENARIO" ] || die "--scenario = '$SCENARIO': no such file"
  SCENARIO="$(cd "$(dirname "$SCENARIO")" && pwd)/$(basename "$SCENARIO")"
fi
mkdir -p "$LOG_DIR" || die "--log-dir = '$LOG_DIR': cannot create it"
LOG="$LOG_DIR/rig.log"

# -- what this machine runs --------------------------------------------------------------
# name:launch-script:service:instance ("-": no liveliness token, checked by its port)
PROCS=()
if [ "$ROLE" = host ] || [ "$ROLE" = all ]; then
  PROCS+=("router:router:router:main")
fi
if [ $SIM = 1 ] && { [ "$ROLE" = array ] || [ "$ROLE" = all ]; }; then
  PROCS+=("can_server:can_server:-:-" "fpga_emulator:fpga_emulator:fpga_emulator:main")
fi
if [ "$ROLE" = array ] || [ "$ROLE" = all ]; then
  PROCS+=("gateway:gateway:gateway:main" "hologram:hologram:hologram:main")
fi
if [ $SIM = 1 ] && { [ "$ROLE" = host ] || [ "$ROLE" = all ]; }; then
  PROCS+=("simulator:simulator:simulator:main")
fi
if [ "$ROLE" = camera ] || [ "$ROLE" = all ]; then
  PROCS+=("camera-H:camera:camera:H" "camera-V:camera:camera:V")
fi
if [ "$ROLE" = host ] || [ "$ROLE" = all ]; then
  PROCS+=("locator:locator:locator:main" "timing:timing:timing:main"
          "controller:controller:controller:main")
fi

# -- flags ---------------------------------------------------------------------------------
ZENOH_FLAGS=() ROUTER_FLAGS=() CTL_FLAGS=() RIG_FLAGS=()
if [ -n "$CONFIG_DIR" ] && [ -f "$CONFIG_DIR/zenoh.json5" ]; then
  ZENOH_FLAGS+=(--zenoh "$CONFIG_DIR/zenoh.json5"); CTL_FLAGS+=(--zenoh "$CONFIG_DIR/zenoh.json5")
  [ -n "$ENDPOINT" ] && { ZENOH_FLAGS+=(--connect "$ENDPOINT"); CTL_FLAGS+=(--connect "$ENDPOINT"); }
else
  ENDPOINT="${ENDPOINT:-tcp/127.0.0.1:7447}"
  ZENOH_FLAGS+=(--connect "$ENDPOINT"); CTL_FLAGS+=(--connect "$ENDPOINT")
fi
if [ -n "$CONFIG_DIR" ] && [ -f "$CONFIG_DIR/router.json5" ]; then
  ROUTER_FLAGS+=(--zenoh "$CONFIG_DIR/router.json5")
  [ -n "$ENDPOINT" ] && ROUTER_FLAGS+=(--listen "$ENDPOINT")
else
  ROUTER_FLAGS+=(--listen "${ENDPOINT:-tcp/127.0.0.1:7447}")
fi
if [ -n "$CONFIG_DIR" ] && [ -f "$CONFIG_DIR/rig.toml" ]; then
  RIG_FLAGS+=(--rig "$CONFIG_DIR/rig.toml"); CTL_FLAGS+=(--rig "$CONFIG_DIR/rig.toml")
fi
BUS_FLAGS=(--set "bus.port=$CAN_PORT" --set "bus.channel=${ACOUSTRAP_CAN_CHANNEL:-acoustrap}")

config_flag() {  # --config for one process from the config dir, when it has one
  local service="$1" instance="$2"
  [ -n "$CONFIG_DIR" ] || return 0
  if [ -f "$CONFIG_DIR/$service-$instance.toml" ]; then echo "--config"; echo "$CONFIG_DIR/$service-$instance.toml"
  elif [ -f "$CONFIG_DIR/$service.toml" ]; then echo "--config"; echo "$CONFIG_DIR/$service.toml"; fi
}

argv_of() {  # the command line of one entry of PROCS, one word per line
  local name script service instance
  IFS=: read -r name script service instance <<<"$1"
  echo bash; echo "$LAUNCH/$script.sh"
  case "$name" in
    can_server) return ;;
    router) printf '%s\n' "${ROUTER_FLAGS[@]}" "${RIG_FLAGS[@]}"; return ;;
    camera-*) echo "$instance" ;;
  esac
  printf '%s\n' "${ZENOH_FLAGS[@]}" "${RIG_FLAGS[@]}"
  config_flag "$service" "$instance"
  case "$name" in
    gateway|fpga_emulator) printf '%s\n' "${BUS_FLAGS[@]}" ;;
    simulator) [ -n "$SCENARIO" ] && { echo --set; echo "scenario=$SCENARIO"; } ;;
  esac
  return 0
}

# -- process management ----------------------------------------------------------------------
declare -A PID=() RESTARTS=() GAVE_UP=()
STOPPING=0 FAILED=0 WAITER=""

say() {  # rig.sh's own events: stdout and the log
  local line
  line="$(date '+%Y-%m-%d %H:%M:%S') rig.sh[$ROLE]: $*"
  echo "$line"; echo "$line" >>"$LOG"
}

# Each process in a session of its own (setsid does not fork here: $! stays its PID), so a
# Ctrl-C in the terminal reaches rig.sh alone and the processes stop in order, not all at once.
SETSID=(); command -v setsid >/dev/null && SETSID=(setsid)

prefix() {  # a process's output into the log, each line prefixed with its name; the prefixer
  # lives in rig.sh's process group, so it ignores the Ctrl-C meant for rig.sh and ends when
  # the process closes its output
  trap '' INT TERM
  exec awk -v n="$1" '{print n " | " $0; fflush()}' >>"$LOG"
}

start() {  # start one entry of PROCS, output prefixed into the log
  local entry="$1" name argv
  name="${entry%%:*}"
  mapfile -t argv < <(argv_of "$entry")
  if [ "$name" = can_server ]; then
    ACOUSTRAP_CAN_PORT="$CAN_PORT" "${SETSID[@]}" "${argv[@]}" > >(prefix "$name") 2>&1 </dev/null &
  else
    "${SETSID[@]}" "${argv[@]}" > >(prefix "$name") 2>&1 </dev/null &
  fi
  PID[$name]=$!
  say "started $name (pid ${PID[$name]}): ${argv[*]:1}"
}

wait_port() {  # until something listens on 127.0.0.1:$1 (or the process $2 is gone)
  local deadline=$((SECONDS + 30))
  while [ $SECONDS -lt $deadline ]; do
    (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null && return 0
    kill -0 "$2" 2>/dev/null || return 1
    sleep 0.1
  done
  return 1
}

tokens_of() {  # service/instance of the given PROCS entries that declare a token
  local e name script service instance
  for e in "$@"; do
    IFS=: read -r name script service instance <<<"$e"
    [ "$service" != "-" ] && echo "$service/$instance"
  done
}

wait_alive() {  # until every given entry's liveliness token is up; 1 if one of them exits
  local tokens e name
  mapfile -t tokens < <(tokens_of "$@")
  [ ${#tokens[@]} -eq 0 ] && return 0
  # in the background: a signal must not wait for it (bash defers traps during a foreground
  # command); stop_all ends it
  "$PY" -m tools.ctl "${CTL_FLAGS[@]}" --timeout-query-s "$ALIVE_TIMEOUT" wait-alive \
    "${tokens[@]}" --timeout-s "$ALIVE_TIMEOUT" >>"$LOG" 2>&1 </dev/null &
  WAITER=$!
  while kill -0 "$WAITER" 2>/dev/null; do
    for e in "$@"; do  # a process that exits meanwhile will not come up: stop waiting
      name="${e%%:*}"
      if ! kill -0 "${PID[$name]}" 2>/dev/null; then
        say "$name exited while rig.sh waited for it"
        kill -TERM "$WAITER" 2>/dev/null; wait "$WAITER" 2>/dev/null; WAITER=""
        return 1
      fi
    done
    sleep 0.2 &
    wait $! 2>/dev/null
  done
  wait "$WAITER"; local code=$?
  WAITER=""
  return $code
}

stop_all() {
  STOPPING=1
  trap '' INT TERM
  say "stopping"
  [ -n "$WAITER" ] && kill -TERM "$WAITER" 2>/dev/null && wait "$WAITER" 2>/dev/null
  local i name pid
  for ((i = ${#PROCS[@]} - 1; i >= 0; i--)); do
    name="${PROCS[$i]%%:*}"; pid="${PID[$name]:-}"
    [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null && kill -TERM "$pid" 2>/dev/null
    # the controller first: it switches the array off while the rest is still up
    if [ -n "$pid" ]; then
      local deadline=$((SECONDS + 10))
      while kill -0 "$pid" 2>/dev/null && [ $SECONDS -lt $deadline ]; do sleep 0.05; done
      if kill -0 "$pid" 2>/dev/null; then
        say "$name (pid $pid) did not stop within 10 s: SIGKILL"; kill -KILL "$pid" 2>/dev/null
      fi
      wait "$pid" 2>/dev/null
      say "stopped $name"
    fi
  done
  [ -n "$READY_FILE" ] && rm -f "$READY_FILE"
  say "all stopped"
  exit $FAILED
}
trap stop_all INT TERM

say "role $ROLE$([ $SIM = 1 ] && echo ' (simulated rig)'), log $LOG"
# A signal ignored when a non-interactive shell starts cannot be trapped (a command started
# with & from a script inherits SIGINT ignored): say so, Ctrl-C will not stop this rig.
if [ "$(trap -p INT)" != "trap -- 'stop_all' SIGINT" ]; then
  say "SIGINT was ignored by whoever started rig.sh: Ctrl-C cannot stop it, SIGTERM does" \
      "(start it as 'env --default-signal=INT bash rig.sh ...' from a background job)"
fi
for entry in "${PROCS[@]}"; do
  start "$entry"
  name="${entry%%:*}"
  if [ "$name" = can_server ] && ! wait_port "$CAN_PORT" "${PID[$name]}"; then
    say "CAN server did not listen on 127.0.0.1:$CAN_PORT"; FAILED=1; stop_all
  fi
done
if wait_alive "${PROCS[@]}"; then
  say "up: $(tokens_of "${PROCS[@]}" | tr '\n' ' ')"
  [ -n "$READY_FILE" ] && echo ready >"$READY_FILE"
else
  say "not every process came up (see $LOG); going on, restarting what dies"
fi

while true; do
  for entry in "${PROCS[@]}"; do
    name="${entry%%:*}"; pid="${PID[$name]}"
    [ -n "${GAVE_UP[$name]:-}" ] && continue
    kill -0 "$pid" 2>/dev/null && continue
    wait "$pid" 2>/dev/null; code=$?
    [ $STOPPING = 1 ] && break 2
    n=${RESTARTS[$name]:-0}
    if [ "$n" -ge "$MAX_RESTARTS" ]; then
      say "$name (pid $pid) exited with code $code; gave up after $n restarts"
      GAVE_UP[$name]=1; FAILED=1
      continue
    fi
    RESTARTS[$name]=$((n + 1))
    say "$name (pid $pid) exited with code $code; restart $((n + 1))/$MAX_RESTARTS in 1 s"
    sleep 1
    start "$entry"
    if [ "$name" = can_server ]; then
      wait_port "$CAN_PORT" "${PID[$name]}" || say "CAN server did not listen again"
    elif wait_alive "$entry"; then
      say "$name alive again"
    else
      say "$name not alive within $ALIVE_TIMEOUT s after its restart"
    fi
  done
  sleep 0.5 &
  wait $! 2>/dev/null   # a signal interrupts this wait at once (the trap then stops all)
done
