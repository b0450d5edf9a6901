#!/usr/bin/env bash
# Start N ArduCopter SITL instances (ArduCopter 4.5 `build/sitl/bin/arducopter`, quad "+") at the
# homes of CONFIG's vehicles and supervise them in the foreground (tools/real_sitl/README.md).
#
#   tools/real_sitl/start_ardupilot.sh N
#
# Instance I (0..N-1) flies vehicle I+1 (configs/fleets/ardupilot_sitl_three.toml): its own
# working directory $RUN_DIR/ardupilot_I (eeprom wiped at every start), `-I I --sysid I+1
# --home LAT,LON,ALT,0` at vehicle I+1's start, MAVLink on TCP 127.0.0.1:5760+10I. An instance
# waits for that TCP client before its simulation runs: once every instance listens, the script
# connects to each (tools.real_sitl.wait_position), waits until it streams LOCAL_POSITION_NED
# (EKF origin set, 27-41 s), disconnects, and writes $RUN_DIR/ready; the companion's
# ready-timeout covers the pre-arm checks after it connects. Stops every instance when it is
# terminated (or when it fails; an instance also exits when this script dies). Run it inside a
# private network namespace: ../shared/REAL_SITL.md.
#
# Environment: ARDUPILOT_DIR (default /work/realsitl/ardupilot), RUN_DIR
# (/work/realsitl/run/ardupilot), CONFIG (configs/launch_three_ardupilot.toml, relative to the
# repository), PYTHON (python3, with pymavlink), READY_TIMEOUT_S (60, to listen), EKF_TIMEOUT_S
# (180, to stream a position).
set -u

N=${1:?usage: start_ardupilot.sh N}
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
ARDUPILOT_DIR=${ARDUPILOT_DIR:-/work/realsitl/ardupilot}
RUN_DIR=${RUN_DIR:-/work/realsitl/run/ardupilot}
CONFIG=${CONFIG:-configs/launch_three_ardupilot.toml}
PYTHON=${PYTHON:-python3}
READY_TIMEOUT_S=${READY_TIMEOUT_S:-60}
EKF_TIMEOUT_S=${EKF_TIMEOUT_S:-180}
BIN="$ARDUPILOT_DIR/build/sitl/bin/arducopter"
DEFAULTS="$ARDUPILOT_DIR/Tools/autotest/default_params/copter.parm"

STACK=ardupilot
# shellcheck source=tools/real_sitl/supervise.sh
. "$REPO/tools/real_sitl/supervise.sh"
probe=
stop_all() {
	[ -n "$probe" ] && kill -TERM "$probe" 2>/dev/null
	stop_instances
}
trap 'log "terminated: stopping ${#pids[@]} instance(s)"; stop_all; exit 0' TERM INT HUP
trap 'stop_all' EXIT

[ -x "$BIN" ] || die "no ArduCopter binary at $BIN (set ARDUPILOT_DIR)"
[ -f "$DEFAULTS" ] || die "no $DEFAULTS"
case "$CONFIG" in /*) ;; *) CONFIG="$REPO/$CONFIG" ;; esac
mkdir -p "$RUN_DIR" || die "cannot create $RUN_DIR"
rm -f "$RUN_DIR/ready"

# one line per vehicle: id lat lon alt_m
mapfile -t HOMES < <(cd "$REPO" && PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" \
	"$PYTHON" -m tools.real_sitl.homes "$CONFIG") || die "homes of $CONFIG"
[ "${#HOMES[@]}" -ge "$N" ] || die "$CONFIG has ${#HOMES[@]} vehicles, $N instances asked"

# true when something listens on TCP port $1 (IPv4 or IPv6; state 0A = LISTEN)
listening() {
	local hex
	hex=$(printf '%04X' "$1")
	awk -v h=":$hex" '$4 == "0A" && substr($2, length($2) - 4) == h {f=1} END {exit !f}' \
		/proc/net/tcp /proc/net/tcp6 2>/dev/null
}

for ((i = 0; i < N; i++)); do
	read -r vid lat lon alt <<<"${HOMES[$i]}"
	dir="$RUN_DIR/ardupilot_$i"
	mkdir -p "$dir"
	(cd "$dir" && exec "$BIN" --model + --speedup 1 --defaults "$DEFAULTS" -w \
		-I "$i" --sysid $((i + 1)) --home "$lat,$lon,$alt,0" >"$dir/out.log" 2>&1) &
	pids[$i]=$!
	log "instance $i (vehicle $vid, sysid $((i + 1)), tcp:127.0.0.1:$((5760 + 10 * i))):" \
		"home $lat,$lon,$alt, pid ${pids[$i]}, log $dir/out.log"
done

for t in $(seq "$READY_TIMEOUT_S"); do
	ok=1
	for ((i = 0; i < N; i++)); do
		kill -0 "${pids[$i]}" 2>/dev/null || die "instance $i exited (see $RUN_DIR/ardupilot_$i/out.log)"
		listening $((5760 + 10 * i)) || ok=0
	done
	[ "$ok" = 1 ] && break
	[ "$t" = "$READY_TIMEOUT_S" ] && die "not every instance listens after ${READY_TIMEOUT_S} s"
	sleep 1 & wait $!
done
# An instance runs only once a client is on its SERIAL0, and streams LOCAL_POSITION_NED only
# once its EKF has an origin (27-41 s); the launcher's pre-flight does not wait that long for it.
# So connect to every instance, wait for its position, and disconnect (it accepts the next
# client, the pre-flight and then the companion, on the same port).
urls=()
for ((i = 0; i < N; i++)); do urls+=("tcp:127.0.0.1:$((5760 + 10 * i))"); done
(cd "$REPO" && PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" \
	exec "$PYTHON" -m tools.real_sitl.wait_position --timeout "$EKF_TIMEOUT_S" "${urls[@]}") &
probe=$!
wait "$probe" || { probe=; die "not every instance streamed a position within ${EKF_TIMEOUT_S} s"; }
probe=
for ((i = 0; i < N; i++)); do
	kill -0 "${pids[$i]}" 2>/dev/null || die "instance $i exited (see $RUN_DIR/ardupilot_$i/out.log)"
done
touch "$RUN_DIR/ready"
log "all $N instances stream their position: $RUN_DIR/ready"

# supervise until terminated
supervise
