#!/usr/bin/env bash
# Start a distributed fcswarm run from a shell: the world, the planner and one process per agent, each
# printed before it starts so that you can run the same commands by hand (or on other machines, with
# their endpoints changed). When every process has exited, the run folder gets its metrics and plots.
#
#   deploy/spawn.sh SCENARIO [RUN_DIR] [--set KEY=VALUE ...]
#
# FCSWARM=... chooses the fcswarm command (default: fcswarm on PATH, else python3 -m fcswarm).
set -euo pipefail
if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
    sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
scenario=$1
shift
run_dir="runs/spawn-$(date +%Y%m%d-%H%M%S)"
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then
    run_dir=$1
    shift
fi
if [ -n "${FCSWARM:-}" ]; then
    read -r -a fc <<< "$FCSWARM"
elif command -v fcswarm > /dev/null; then
    fc=(fcswarm)
else
    fc=(python3 -m fcswarm)
fi
plan=$("${fc[@]}" plan "$scenario" --run-dir "$run_dir" "$@")
pids=()
stop() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2> /dev/null || true; done
    wait
}
trap stop INT TERM
while IFS=$'\t' read -r name cmd; do
    echo "$cmd"
    bash -c "exec $cmd" > "$run_dir/logs/$name.log" 2>&1 &
    pids+=($!)
done <<< "$plan"
failed=0
for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
trap - INT TERM
"${fc[@]}" collect "$run_dir" || failed=1
exit $failed
