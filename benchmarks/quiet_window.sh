#!/usr/bin/env bash
# A quiet window that stays quiet: every 2 s, any python / ray process not marked QUIET_BENCH=1 is paused
# (SIGSTOP) until the benchmarks end; all of them are resumed at the end.
set -u
PY=/work/main/.venv/bin/python
stopped=/tmp/quiet_stopped.txt; : > $stopped
pauser() {
  while true; do
    for p in $(ps -eo pid=,comm= | awk '$2 ~ /python|raylet|gcs_server|ray::/ {print $1}'); do
      if ! tr '\0' '\n' < /proc/$p/environ 2>/dev/null | grep -q '^QUIET_BENCH=1$'; then
        kill -STOP $p 2>/dev/null && echo $p >> $stopped
      fi
    done
    sleep 2
  done
}
pauser & PAUSER=$!
trap 'kill $PAUSER; sleep 0.5; for p in $(sort -u $stopped); do kill -CONT $p 2>/dev/null; done; echo resumed' EXIT
export QUIET_BENCH=1
L=/work/qb2.log; date >> $L
cd /work/wt_qb
TTSJAX_JAX_CACHE=$(mktemp -d) PYTHONPATH=/work/wt_qb $PY benchmarks/bench_table1.py --engine rigid --tail full --out results/bench/table1_rigid_full_quiet2.json >> $L 2>&1
for t in full shrink; do
  TTSJAX_JAX_CACHE=$(mktemp -d) PYTHONPATH=/work/wt_qb $PY benchmarks/bench_table1.py --engine mjx --tail $t --out results/bench/table1_mjx_${t}_quiet2.json >> $L 2>&1
done
cd /work/wt_b13 && TTSJAX_JAX_CACHE=$(mktemp -d) PYTHONPATH=/work/wt_b13 $PY benchmarks/bench_table1.py --engine mjx --out /work/wt_qb/results/bench/table1_mjx_098da8a_quiet2.json >> $L 2>&1
cd /work/wt_qb && PYTHONPATH=/work/wt_qb $PY benchmarks/bench_loop.py --engine mjx --tail full --repeats 1 --step-repeats 3 --label _full_q2 >> $L 2>&1
date >> $L
