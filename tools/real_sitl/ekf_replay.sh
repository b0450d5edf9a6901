#!/usr/bin/env bash
# Replay EKF2 on one SIH flight's logged sensors with changed parameters (PX4's own ekf2
# replay, rc.replay): the same IMU, GNSS, baro and magnetometer samples, so a parameter's effect
# is seen without the run-to-run noise. For docs/notes/px4_ekf_drift.md.
#
#   tools/real_sitl/ekf_replay.sh ULOG OUTDIR [NAME VALUE]...
#
# Writes OUTDIR/replay_params.txt (the overrides), OUTDIR/out.log and OUTDIR/replayed.ulg (the
# replayed estimator's topics, on the original's clock). Runs in a private network namespace
# with a private /tmp, like the start scripts. PX4_BUILD as in start_px4.sh.
set -eu
ULOG=$(realpath "${1:?usage: ekf_replay.sh ULOG OUTDIR [NAME VALUE]...}")
OUT=${2:?usage: ekf_replay.sh ULOG OUTDIR [NAME VALUE]...}
shift 2
PX4_BUILD=${PX4_BUILD:-/work/realsitl/px4/build/px4_sitl_default}
mkdir -p "$OUT"
OUT=$(realpath "$OUT")
rm -rf "$OUT/log"
: >"$OUT/replay_params.txt"
while [ $# -ge 2 ]; do
	echo "$1 $2" >>"$OUT/replay_params.txt"
	shift 2
done
unshare --net --mount bash -c "ip link set lo up; mount -t tmpfs tmpfs /tmp; cd '$OUT' &&
	replay_mode=ekf2 replay='$ULOG' nice -n 10 '$PX4_BUILD/bin/px4' -d '$PX4_BUILD/etc' >out.log 2>&1"
mv "$(ls "$OUT"/log/*/*_replayed.ulg | tail -1)" "$OUT/replayed.ulg"
rm -rf "$OUT/log"
