#!/usr/bin/env bash
# Run CI's command (`bash .ci/run`: set-up from nothing, then the whole suite) RUNS times, each
# in a fresh clone of REPO at REV, beside a nice-19 busy loop on one core (killed on exit).
# Each run is logged in OUT/fresh_<k>.log and summed up in OUT/summary.txt with its wall time
# and the machine's load average. Stops starting runs at STOP_AT (UTC HHMM), if set.
# Usage: tests/scripts/fresh_clone_runs.sh RUNS OUT [REPO [REV]]
set -u
runs=$1 out=$(realpath -m "$2") repo=${3:-$(git rev-parse --show-toplevel)} rev=${4:-HEAD}
rev=$(git -C "$repo" rev-parse "$rev")
mkdir -p "$out"
. "$(dirname "$0")/busy_loop.sh"
for k in $(seq 1 "$runs"); do
  past_stop_at "$k" "$out/summary.txt" "fresh" && break
  clone=$(mktemp -d /tmp/athena_fresh_XXXXXX)
  git clone -q "$repo" "$clone" && git -C "$clone" checkout -q "$rev"
  t0=$(date +%s)
  echo "$(date -u +%H:%M:%S) run $k of ${rev:0:7} in $clone, load" \
       "$(cut -d' ' -f1-3 /proc/loadavg)" >> "$out/summary.txt"
  (cd "$clone" && CI=true bash .ci/run) > "$out/fresh_$k.log" 2>&1
  rc=$?
  echo "$(date -u +%H:%M:%S) run $k rc $rc in $(( $(date +%s) - t0 )) s, load" \
       "$(cut -d' ' -f1-3 /proc/loadavg): $(grep -E '[0-9]+ (passed|failed)' "$out/fresh_$k.log" \
       | tail -1)" >> "$out/summary.txt"
  grep '^FAILED' "$out/fresh_$k.log" >> "$out/summary.txt"
  [ "$rc" -ne 0 ] || rm -rf "$clone"
done
