#!/usr/bin/env bash
# GPU check (issue #12): the CUDA tests, then `bench latency` and `bench matching` on --device cuda.
# Usage (repository root, on a machine with a CUDA build of torch and a GPU):
#   bash benchmarks/gpu_check.sh            # JSON + PNG into benchmarks/results/gpu/
# Env: PYTHON (default .venv/bin/python, else python3), QUICK=1 for the smoke versions of the benchmarks.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"; [ -x "$PY" ] || PY=python3
OUT=benchmarks/results/gpu
mkdir -p "$OUT"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}" ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
"$PY" - <<'PY'
import sys, torch
if not torch.cuda.is_available():
    sys.exit(f"gpu_check: no CUDA device (torch {torch.__version__}, cuda build: {torch.version.cuda})")
print("gpu_check:", torch.cuda.get_device_name(0), "torch", torch.__version__, "cuda", torch.version.cuda)
PY
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/nvidia-smi.csv" || true
Q=(); [ "${QUICK:-0}" = 1 ] && Q=(--quick)
"$PY" -m pytest -q test/test_cuda.py test/test_matching.py -k "cuda" 2>&1 | tee "$OUT/tests.log"
"$PY" -m semcond_core.cli bench matching --device cuda "${Q[@]}" --json "$OUT/matching.json" --plot "$OUT/matching.png"
"$PY" -m semcond_core.cli bench latency --device cuda "${Q[@]}" --json "$OUT/latency.json" --plot "$OUT/latency.png"
echo "gpu_check: results in $OUT"
