#!/usr/bin/env bash
# GPU readiness: install the project with its GPU extra into a venv and run the Table-1, flight, depth and
# scorer benchmarks (and the one-device evaluator throughput) on the accelerator, writing results/bench/gpu_*.json.
#
#   benchmarks/device_check.sh                       # a machine with a registry: pip install -e ".[gpu]"
#   WHEELS=wheels/ benchmarks/device_check.sh        # offline: the wheels folder holds what is missing
#   QUICK=1 benchmarks/device_check.sh               # smaller sizes (a few minutes in all)
#
# The venv is made with --system-site-packages, so a machine whose Python already holds JAX with CUDA (the lent
# GPU machines, /work/shared/STACK.md item 11) keeps it and needs only mujoco / mujoco-mjx and this project;
# without WHEELS pip installs the `gpu` extra (jax[cuda12]). Each benchmark runs under its own time limit
# (seconds: SCORER_S, DEPTH_S, FLIGHT_S, TABLE1_S, DEVICES_S) so one slow step cannot use up the machine;
# a step that fails or runs out is reported and the next one runs. The depth benchmark and every evaluation
# use the JAX ray caster (MuJoCo's C caster is a host callback, CPU only). Exit status: 0 if JAX saw a GPU and
# every step finished, 1 otherwise.
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-gpu}
OUT=${OUT_DIR:-results/bench}
QUICK=${QUICK:-0}
mkdir -p "$OUT"

python3 -m venv --system-site-packages "$VENV" || exit 1
PY="$VENV/bin/python"
if [ -n "${WHEELS:-}" ]; then
  "$PY" -m pip install -q --no-index --find-links "$WHEELS" mujoco mujoco-mjx || exit 1
  "$PY" -m pip install -q --no-index --no-deps --no-build-isolation -e . || exit 1
else
  "$PY" -m pip install -q -e ".[gpu]" || exit 1
fi

export JAX_PLATFORMS=cuda            # the accelerator or an error: never a silent fall back to the CPU
export TTSJAX_JAX_CACHE=${TTSJAX_JAX_CACHE:-$PWD/.cache-gpu/jax}
"$PY" - <<'PY' | tee "$OUT/gpu_devices.json" || exit 1
import json, jax
devs = jax.devices()
assert jax.default_backend() == "gpu", jax.default_backend()
print(json.dumps({"backend": jax.default_backend(), "jax": jax.__version__,
                  "devices": [str(d) for d in devs], "kinds": sorted({d.device_kind for d in devs})}))
PY

status=0
step() {   # step NAME SECONDS COMMAND...
  local name=$1 limit=$2; shift 2
  echo "== $name (at most ${limit} s): $*"
  local t0=$SECONDS
  timeout "$limit" "$@"
  local rc=$?
  echo "== $name: exit $rc after $((SECONDS - t0)) s"
  [ $rc -eq 0 ] || status=1
}

if [ "$QUICK" = 1 ]; then
  step scorer "${SCORER_S:-120}" "$PY" benchmarks/bench_scorer.py --repeats 2 --out "$OUT/gpu_scorer.json"
  step depth "${DEPTH_S:-150}" "$PY" benchmarks/bench_depth.py --quick --out "$OUT/gpu_depth.json"
  step flight "${FLIGHT_S:-150}" "$PY" benchmarks/bench_flight.py --batches 256 4096 --reps 2 --out "$OUT/gpu_flight.json"
  step table1 "${TABLE1_S:-240}" "$PY" benchmarks/bench_table1.py --engine mjx --episodes 256 --batch-size 768 \
    --out "$OUT/gpu_table1_mjx_768.json"
else
  step scorer "${SCORER_S:-150}" "$PY" benchmarks/bench_scorer.py --out "$OUT/gpu_scorer.json"
  step depth "${DEPTH_S:-200}" "$PY" benchmarks/bench_depth.py --batches 256 1024 --out "$OUT/gpu_depth.json"
  step flight "${FLIGHT_S:-200}" "$PY" benchmarks/bench_flight.py --batches 256 4096 16384 --out "$OUT/gpu_flight.json"
  # full Table-1 size (3,005 episodes, Par 3 Ser 2, 32²), every episode in one batch where memory allows
  step table1 "${TABLE1_S:-420}" "$PY" benchmarks/bench_table1.py --engine mjx --batch-size 3005 \
    --out "$OUT/gpu_table1_mjx.json"
  step devices "${DEVICES_S:-240}" "$PY" benchmarks/bench_devices.py --platform gpu --devices 1 \
    --episodes 1418 --batch-size 1418 --out "$OUT/gpu_devices_scaling.json"
fi
ls -l "$OUT"/gpu_*.json
exit $status
