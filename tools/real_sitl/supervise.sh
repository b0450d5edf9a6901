# Sourced by start_px4.sh and start_ardupilot.sh (set STACK and RUN_DIR first): logging, and
# stopping and supervising the instances whose pids are in the array `pids` (instance i logs
# to $RUN_DIR/${STACK}_i/out.log). A script's own stop_all calls stop_instances.

pids=()
log() { echo "[start_$STACK $(date -u +%H:%M:%S)] $*"; }
die() { log "error: $*"; stop_all; exit 1; }

# TERM every instance, KILL what is still there after 5 s
stop_instances() {
	local p
	for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
	for p in "${pids[@]}"; do
		for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
		kill -KILL "$p" 2>/dev/null
		wait "$p" 2>/dev/null
	done
	pids=()
}

# until every instance has exited; one that exits is reported, the others keep flying
supervise() {
	local i
	while [ "${#pids[@]}" -gt 0 ]; do
		wait -n "${pids[@]}" 2>/dev/null
		for i in "${!pids[@]}"; do
			if ! kill -0 "${pids[$i]}" 2>/dev/null; then
				log "instance $i exited (see $RUN_DIR/${STACK}_$i/out.log)"
				unset "pids[$i]"
			fi
		done
	done
	log "every instance exited"
}
