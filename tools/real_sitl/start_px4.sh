#!/usr/bin/env bash
# Start N PX4 SIH instances (PX4 v1.15 px4_sitl_default, airframe 10040 sihsim_quadx) at the
# homes of CONFIG's vehicles and supervise them in the foreground (tools/real_sitl/README.md).
#
#   tools/real_sitl/start_px4.sh N
#
# Instance i (0..N-1) flies vehicle i+1 (configs/fleets/px4_sitl_three.toml): its own working
# directory $RUN_DIR/px4_i, PX4_HOME_LAT/LON = vehicle i+1's start, SIH_LOC_H0 = CONFIG's
# [team_frame] alt_m, MAV_SYS_ID i+1, onboard link to 127.0.0.1:14540+i. Writes $RUN_DIR/ready
# when every instance has logged "Ready for takeoff"; stops every instance when it is
# terminated (or when it fails). Run it inside a private network namespace with a private
# /tmp (PX4 keeps its lock files and sockets there): ../shared/REAL_SITL.md.
#
# Environment: PX4_BUILD (default /work/realsitl/px4/build/px4_sitl_default), RUN_DIR
# (/work/realsitl/run/px4), CONFIG (configs/launch_three_px4.toml, relative to the repository),
# PYTHON (python3), READY_TIMEOUT_S (240, per boot), PX4_PARAMS (optional "NAME=VALUE ..." set
# and saved like SIH_LOC_H0 at the first boot, for experiments: e.g. "EKF2_GPS_DELAY=0"; give
# such a run a RUN_DIR of its own, since the saved values stay there).
set -u

N=${1:?usage: start_px4.sh N}
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
PX4_BUILD=${PX4_BUILD:-/work/realsitl/px4/build/px4_sitl_default}
RUN_DIR=${RUN_DIR:-/work/realsitl/run/px4}
CONFIG=${CONFIG:-configs/launch_three_px4.toml}
PYTHON=${PYTHON:-python3}
READY_TIMEOUT_S=${READY_TIMEOUT_S:-240}
PX4="$PX4_BUILD/bin/px4"

STACK=px4
# shellcheck source=tools/real_sitl/supervise.sh
. "$REPO/tools/real_sitl/supervise.sh"
stop_all() { stop_instances; }
trap 'log "terminated: stopping ${#pids[@]} instance(s)"; stop_all; exit 0' TERM INT HUP
trap 'stop_all' EXIT

[ -x "$PX4" ] || die "no PX4 binary at $PX4 (set PX4_BUILD)"
case "$CONFIG" in /*) ;; *) CONFIG="$REPO/$CONFIG" ;; esac
mkdir -p "$RUN_DIR" || die "cannot create $RUN_DIR"
rm -f "$RUN_DIR/ready"

# one line per vehicle: id lat_e7 lon_e7 alt_m (SIH_LOC_LAT0/LON0 are integers in 1e-7 deg)
mapfile -t HOMES < <(cd "$REPO" && PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" \
	"$PYTHON" -m tools.real_sitl.homes --e7 "$CONFIG") || die "homes of $CONFIG"
[ "${#HOMES[@]}" -ge "$N" ] || die "$CONFIG has ${#HOMES[@]} vehicles, $N instances asked"
H0=$(awk '/^\[team_frame\]/{f=1; next} /^\[/{f=0} f && $1=="alt_m"{print $3; exit}' "$CONFIG")
[ -n "$H0" ] || die "no [team_frame] alt_m in $CONFIG"

# boot instance $1 in the background (appends its pid to pids), log to px4_$1/out.log
boot() {
	local i=$1 vid lat lon alt dir
	read -r vid lat lon alt <<<"${HOMES[$i]}"
	dir="$RUN_DIR/px4_$i"
	mkdir -p "$dir"
	: >"$dir/out.log"
	(cd "$dir" && PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \
		PX4_HOME_LAT=$lat PX4_HOME_LON=$lon exec "$PX4" -i "$i" -d "$PX4_BUILD/etc" \
		>"$dir/out.log" 2>&1) &
	pids[$i]=$!
	log "instance $i (vehicle $vid, sysid $((i + 1)), onboard 127.0.0.1:$((14540 + i))):" \
		"home $lat,$lon e-7 deg, pid ${pids[$i]}, log $dir/out.log"
}

# wait until every instance's log has $1 (extended regex); fail on a dead instance
wait_logs() {
	local pat=$1 t i ok
	for t in $(seq "$READY_TIMEOUT_S"); do
		ok=1
		for ((i = 0; i < N; i++)); do
			kill -0 "${pids[$i]}" 2>/dev/null || die "instance $i exited (see $RUN_DIR/px4_$i/out.log)"
			grep -qE "$pat" "$RUN_DIR/px4_$i/out.log" || ok=0
		done
		[ "$ok" = 1 ] && return 0
		sleep 1 & wait $!
	done
	die "no '$pat' from every instance within ${READY_TIMEOUT_S} s"
}

param() { "$PX4_BUILD/bin/px4-param" --instance "$1" "${@:2}"; }

# 1. SIH's ground altitude is read at boot: set and save it where it differs, then boot again
for ((i = 0; i < N; i++)); do boot "$i"; done
wait_logs 'Startup script returned successfully|Ready for takeoff'
reboot=0
for ((i = 0; i < N; i++)); do
	cur=$(param "$i" show -q SIH_LOC_H0 2>/dev/null | tr -d '[:space:]')
	if awk -v a="$cur" -v b="$H0" 'BEGIN { exit !(a == "" || (a - b) ^ 2 > 1e-6) }'; then
		log "instance $i: SIH_LOC_H0 $cur -> $H0 (saved; boots again)"
		param "$i" set SIH_LOC_H0 "$H0" >/dev/null && param "$i" save >/dev/null ||
			die "instance $i: cannot set SIH_LOC_H0"
		reboot=1
	fi
done
for kv in ${PX4_PARAMS:-}; do
	name=${kv%%=*} val=${kv#*=}
	for ((i = 0; i < N; i++)); do
		cur=$(param "$i" show -q "$name" 2>/dev/null | tr -d '[:space:]')
		if awk -v a="$cur" -v b="$val" 'BEGIN { exit !(a == "" || (a - b) ^ 2 > 1e-9) }'; then
			log "instance $i: $name $cur -> $val (PX4_PARAMS; saved; boots again)"
			param "$i" set "$name" "$val" >/dev/null && param "$i" save >/dev/null ||
				die "instance $i: cannot set $name"
			reboot=1
		fi
	done
done
if [ "$reboot" = 1 ]; then
	stop_all
	for ((i = 0; i < N; i++)); do boot "$i"; done
fi

# 2. ready when every instance says so (about 30 s after boot)
wait_logs 'Ready for takeoff'
for ((i = 0; i < N; i++)); do
	h=$(param "$i" show -q SIH_LOC_H0 2>/dev/null | tr -d '[:space:]')
	log "instance $i ready for takeoff (SIH_LOC_H0 $h)"
done
touch "$RUN_DIR/ready"
log "all $N instances ready: $RUN_DIR/ready"

# 3. supervise until terminated
supervise
