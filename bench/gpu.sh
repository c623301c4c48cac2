#!/usr/bin/env bash
# GPU part of the device x precision benchmark (bench/device_bench.py, issue 4): one short
# call, at most ~5 minutes, one table per problem printed at the end.
#
#   bash bench/gpu.sh            # from the repository root or anywhere
#
# Needs a Python with the project's dependencies and pyopencl (`pip install -e '.[opencl]'`;
# .venv/bin/python is used when present, else $PYTHON or python3). Builds nothing. When the
# NVIDIA driver ships libnvidia-opencl but no ICD file, one is written to a temporary
# directory and OCL_ICD_VENDORS points there. Per problem: the GPU rows (pcg x the four
# precisions), C* from a longer float64 pcg run on the GPU, a Ceres row when pycolmap is
# importable, and numpy rows only on the FAISCEAU_BENCH_CPU_PROBLEMS. Environment knobs:
# FAISCEAU_BENCH_DEVICE (an OpenCL spec; default the first GPU), FAISCEAU_BENCH_PROBLEMS
# (device_bench tokens, default "3000x600000 1000x200000 200x40000 ladybug trafalgar": the
# largest problem of the synthetic scaling series, the target's, first, so a spent budget
# skips the small ones), FAISCEAU_BENCH_REFERENCES (known C* values as device_bench
# --reference NAME=COST, skipping those problems' reference runs; default 3000x600000's, the
# converged cholmod cost of docs/benchmarks.md's scaling block), FAISCEAU_BENCH_CPU_PROBLEMS (default
# "ladybug trafalgar"), FAISCEAU_BENCH_MAX_ITERATIONS (default 50), FAISCEAU_BENCH_BUDGET_S
# (default 270, shared by the problems; cases not started in time are listed as skipped),
# OUT (where device_gpu.jsonl and the logs are written; default a temporary directory).
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
if ! "$PY" -c "import numpy, scipy, pydantic, pyopencl" 2>/dev/null; then
  echo "gpu.sh: $PY lacks numpy/scipy/pydantic/pyopencl: pip install -e '.[opencl]'" >&2
  exit 2
fi
if [ -z "${OCL_ICD_VENDORS:-}" ] && ! ls /etc/OpenCL/vendors/*.icd >/dev/null 2>&1; then
  lib=$(ldconfig -p 2>/dev/null | awk '/libnvidia-opencl\.so\.1/ {print $NF; exit}')
  if [ -n "$lib" ]; then
    icd_dir=$(mktemp -d)
    echo "$lib" > "$icd_dir/nvidia.icd"
    export OCL_ICD_VENDORS=$icd_dir
  fi
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version \
  --format=csv,noheader
"$PY" -m solver devices
DEVICE=${FAISCEAU_BENCH_DEVICE:-$("$PY" -c "
from solver.backends.opencl import devices
gpus = [d['spec'] for d in devices() if d['type'] == 'gpu']
print(gpus[0] if gpus else '')")}
if [ -z "$DEVICE" ]; then
  echo "gpu.sh: no OpenCL GPU device found (set FAISCEAU_BENCH_DEVICE to use another)" >&2
  exit 3
fi
OUT=${OUT:-$(mktemp -d)}
mkdir -p "$OUT"
ROWS="$OUT/device_gpu.jsonl"
: > "$ROWS"
BUDGET=${FAISCEAU_BENCH_BUDGET_S:-270}
CPU_PROBLEMS=" ${FAISCEAU_BENCH_CPU_PROBLEMS:-ladybug trafalgar} "
START=$SECONDS
warm=""
references=()
for ref in ${FAISCEAU_BENCH_REFERENCES:-3000x600000=6.7118359e+05}; do
  references+=(--reference "$ref")
done
for problem in ${FAISCEAU_BENCH_PROBLEMS:-3000x600000 1000x200000 200x40000 ladybug trafalgar}; do
  left=$((BUDGET - (SECONDS - START)))
  if [ "$left" -lt 20 ]; then echo "gpu.sh: time budget spent, skipping $problem" >&2; continue; fi
  if [[ $problem =~ ^[0-9]+x[0-9]+$ ]]; then which=(--problems --synthetic "$problem")
  else which=(--problems "$problem" --synthetic); fi
  cpu=(--no-cpu); [[ $CPU_PROBLEMS == *" $problem "* ]] && cpu=()
  # --budget-s stops starting cases in time; timeout (whole process group) is the backstop.
  timeout --kill-after=10 "$((left + 30))" "$PY" -m bench.device_bench "${which[@]}" \
    --device "$DEVICE" --reference-device "$DEVICE" "${references[@]}" "${cpu[@]}" $warm \
    --max-iterations "${FAISCEAU_BENCH_MAX_ITERATIONS:-50}" --time-limit 60 \
    --reference-time-limit 90 --budget-s "$left" --append "$ROWS" > "$OUT/$problem.log" 2>&1 \
    || echo "gpu.sh: $problem stopped early (exit $?; see $OUT/$problem.log)" >&2
  warm=--no-warm-up
done
echo "device $DEVICE; rows in $ROWS; $((SECONDS - START)) s"
"$PY" -m bench.device_bench --print "$ROWS"
