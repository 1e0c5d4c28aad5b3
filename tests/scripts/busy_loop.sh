# Sourced by the scripts that run tests beside a load: a nice-19 busy loop on one core, killed
# when the sourcing script exits, and the STOP_AT (UTC HHMM) check before each run.
nice -n 19 sh -c 'while :; do :; done' &
busy=$!
trap 'kill $busy' EXIT

# past_stop_at K SUMMARY LABEL: true (and logged) when run K should not start.
past_stop_at() {
  if [ -n "${STOP_AT:-}" ] && [ "$(date -u +%H%M)" -ge "$STOP_AT" ]; then
    echo "$(date -u +%H:%M:%S) $3: not starting run $1 (STOP_AT $STOP_AT)" >> "$2"
    return 0
  fi
  return 1
}
