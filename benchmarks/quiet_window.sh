#!/usr/bin/env bash
# Run a benchmark command in a quiet window on a shared machine: every 2 s, any python / Ray process that is not
# the command's (marked QUIET_BENCH=1 in its environment) is paused with SIGSTOP; every paused process is resumed
# (SIGCONT) when the command ends, however it ends. Paused jobs lose no work; they resume where they stopped.
#   bash benchmarks/quiet_window.sh python benchmarks/bench_table1.py --engine mjx --tail full
# The figures of results/README.md, "one quiet window", were measured this way (bench_table1.py with an empty
# TTSJAX_JAX_CACHE per run, then bench_loop.py).
set -u
stopped=$(mktemp)
pauser() {
  while true; do
    for p in $(ps -eo pid=,comm= | awk '$2 ~ /python|raylet|gcs_server|ray::/ {print $1}'); do
      if ! tr '\0' '\n' < "/proc/$p/environ" 2>/dev/null | grep -q '^QUIET_BENCH=1$'; then
        kill -STOP "$p" 2>/dev/null && echo "$p" >> "$stopped"
      fi
    done
    sleep 2
  done
}
pauser & PAUSER=$!
trap 'kill $PAUSER 2>/dev/null; sleep 0.5; for p in $(sort -u "$stopped"); do kill -CONT "$p" 2>/dev/null; done; rm -f "$stopped"' EXIT
QUIET_BENCH=1 "$@"
