#!/usr/bin/env bash
# Run test files RUNS times beside a nice-19 busy loop on one core (the busy loop is killed on
# exit), each run logged in OUT/<name>_<k>.log and summed up in OUT/summary.txt with the
# machine's load average. FILES default to the ROS tests (the files that use rclpy or start
# nodes). Stops starting runs at STOP_AT (UTC HHMM), if set.
# Usage: tests/scripts/under_load.sh RUNS OUT NAME [FILES...]
set -u
runs=$1 out=$2 name=$3; shift 3
files=("$@")
[ ${#files[@]} -gt 0 ] || mapfile -t files < <(grep -l "nodes_harness\|rclpy" tests/test_*.py)
mkdir -p "$out"
. "$(dirname "$0")/busy_loop.sh"
for k in $(seq 1 "$runs"); do
  past_stop_at "$k" "$out/summary.txt" "$name" && break
  t0=$(date +%s)
  echo "$(date -u +%H:%M:%S) $name $k start, load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$out/summary.txt"
  nice -n 10 .venv/bin/python -m pytest -q -p no:cacheprovider -rf "${files[@]}" \
    > "$out/${name}_$k.log" 2>&1
  rc=$?
  echo "$(date -u +%H:%M:%S) $name $k rc $rc in $(( $(date +%s) - t0 )) s, load" \
       "$(cut -d' ' -f1-3 /proc/loadavg): $(tail -1 "$out/${name}_$k.log")" >> "$out/summary.txt"
  grep '^FAILED' "$out/${name}_$k.log" >> "$out/summary.txt"
done
