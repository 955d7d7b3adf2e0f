#!/usr/bin/env bash
# The GPU check: what a session lent a GPU runs on it, in one call of at most 8 minutes (the
# steps' limits add up to 470 s).
#
#     experiments/tools/gpu_check.sh [--quick] [REPORT_DIR]      (from the repository root)
#
# It needs jax (with its GPU plugin where there is a GPU), jax-md (since 2026-12-23 a requirement:
# the neighbour lists are its NeighborList values; jaxchute imports only jax_md.partition, which
# needs absl-py and jraph), numpy, h5py, optax, pytest, hypothesis and matplotlib, and runs
# jaxchute from the checkout (PYTHONPATH=.), so it needs no install of jaxchute. Steps, each with its own time
# limit so that one hang does not take the rest:
#   1. the device jax sees and its memory;
#   2. the tests that exercise the device: runs, sweeps (sharded over the devices there are),
#      exact derivatives (forward and reverse mode), the driver's recovery (overflow, faults);
#   3. one study case (2000 beads at 30 degrees), compiled and then from its compiled programs,
#      with its particle-steps per second (experiments/tools/bench.py);
#   4. the four-angle sweep's first 0.5 s as one vmapped program on one device, and its cases one
#      after another (experiments/tools/bench_sweep.py);
#   5. a forward-mode (jvp) run of the small case through the driver;
#   6. the periodic chute at 32k and 128k particles (experiments/tools/bench_lammps.py without LAMMPS:
#      configs/periodic.toml settled for 0.1 s, tiled 4 x 4 and 8 x 8, 500 steps each).
# It writes REPORT_DIR/gpu_<platform>_<date>.md (default experiments/results) and the logs beside
# it in REPORT_DIR/gpu_<platform>_<date>_logs/. --quick: a CPU trial of the same steps at a
# fraction of the size (a 0.3 s case, a 0.1 s sweep) with 4x the time limits, to know that it works.
set -uo pipefail
cd "$(dirname "$0")/.."
quick=0
if [ "${1:-}" = "--quick" ]; then quick=1; shift; fi
dir="${1:-experiments/results}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=3
platform=$(timeout 120 python3 -c "import jax; print(jax.devices()[0].platform)" 2>/dev/null || echo unknown)
stamp="$(date -u +%Y%m%d_%H%M)"
report="$dir/gpu_${platform}_${stamp}.md"
logs="$dir/gpu_${platform}_${stamp}_logs"
mkdir -p "$logs"
start=$(date +%s)

# step NAME LIMIT_S COMMAND...: runs COMMAND with a time limit, logs it, adds a row to the report
rows=()
step() {
  local name="$1" limit="$2"; shift 2
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$logs/$name.log" 2>&1
  local rc=$?
  local t=$(( $(date +%s) - t0 ))
  local verdict="ok"; [ $rc -eq 124 ] && verdict="timed out (${limit} s)"; [ $rc -ne 0 ] && [ $rc -ne 124 ] && verdict="exit $rc"
  local command="$*"
  rows+=("| $name | $verdict | $t s | \`${command%%$'\n'*}\` |")
  echo "[gpu_check $(date -u +%H:%M:%S)] $name: $verdict in $t s"
}

if [ $quick = 1 ]; then
  tests=(tests/test_run.py tests/test_sweep.py tests/test_gradients.py tests/test_in_play.py)
  case_args=(--angle 30 --precisions float32 --no-liggghts --set run.t_end=0.3)
  sweep_args=(--t-end 0.1 --no-liggghts --cpu-devices 0)
  periodic_args=(--settle 0.01 --tiles 1,2 --steps 100 --procs "" --physics 0)
  slow=4  # the CPU's time limits: 4x the GPU's
else
  tests=(tests/test_run.py tests/test_sweep.py tests/test_gradients.py tests/test_in_play.py)
  case_args=(--angle 30 --precisions float32 --no-liggghts)
  sweep_args=(--t-end 0.5 --no-liggghts --cpu-devices 0)
  periodic_args=(--settle 0.1 --tiles 4,8 --steps 500 --procs "" --physics 0)
  slow=1
fi

step device $((30 * slow)) python3 -c "
import jax
for d in jax.devices():
    print(d.platform, d.device_kind, d.id, (d.memory_stats() or {}).get('bytes_limit', 'n/a'))
print('jax', jax.__version__)"
step tests $((90 * slow)) python3 -m pytest -q -x -p no:cacheprovider "${tests[@]}"
step study_case $((120 * slow)) python3 -m experiments.tools.bench "${case_args[@]}" --json "$logs/study_case.json"
step sweep $((100 * slow)) python3 -m experiments.tools.bench_sweep "${sweep_args[@]}" --json "$logs/sweep.json"
step jvp $((40 * slow)) python3 -c "
import time, jaxchute
jaxchute.configure()
from jaxchute import estimators
from jaxchute.config import load_config
cfg = load_config('configs/small.toml', ['run.t_end=0.3'])
t0 = time.perf_counter()
(run,) = estimators.tangent_run(cfg, [(30.0, 0)], damping=300.0)
print('forward-mode run of configs/small.toml to 0.3 s:', round(time.perf_counter() - t0, 1), 's')
print('exited', run.results.n_exited, '; mean d exit time / d angle', float(run.d_exit_time.mean()), 's/deg')"
step periodic $((90 * slow)) python3 -m experiments.tools.bench_lammps "${periodic_args[@]}" --runs "$logs/periodic_runs" --out "$logs/periodic.md"

{
  echo "# GPU check on ${platform}, $(date -u '+%Y-%m-%d %H:%M') UTC"
  echo
  echo "Written by \`experiments/tools/gpu_check.sh$([ $quick = 1 ] && echo ' --quick')\` at git $(git rev-parse --short HEAD 2>/dev/null || echo '?'); $(( $(date +%s) - start )) s in all. Logs: \`$(basename "$logs")/\`."
  echo
  echo '```'
  cat "$logs/device.log"
  echo '```'
  echo
  echo "| step | result | wall | command |"
  echo "| --- | --- | ---: | --- |"
  printf '%s\n' "${rows[@]}"
  echo
  echo "## Tests"
  echo '```'
  tail -n 5 "$logs/tests.log"
  echo '```'
  for name in study_case sweep; do
    echo
    echo "## ${name/_/ }"
    echo '```'
    grep -E "particle-steps|wall|ratio|jaxchute|^\|" "$logs/$name.log" | tail -n 20
    echo '```'
  done
  echo
  echo "## periodic chute"
  echo '```'
  grep -E "^\|" "$logs/periodic.md" 2>/dev/null || tail -n 5 "$logs/periodic.log"
  echo '```'
  echo
  echo "## jvp"
  echo '```'
  tail -n 3 "$logs/jvp.log"
  echo '```'
} > "$report"
echo "wrote $report"
