#!/usr/bin/env bash
# The GPU check of issue 14, one command, under 5 minutes on one GPU: the CUDA tests, then the stage breakdown of
# scripts/bench_registration.py --stages with the model on the GPU (hd2reg.device=cuda: pyramid, encoder and
# decoder there; sampling, RANSAC, local matching and GICP stay on the host), FPFH on the CPU in the same run.
#
#   scripts/gpu_check.sh [OUT]                 # OUT defaults to results/gpu_check
#   DEVICE=cpu MAX_PAIRS=2 FRAMES=30 scripts/gpu_check.sh /tmp/gpu_check_smoke   # the script itself, no GPU
#
# Prints torch's CUDA facts, `pytest -m cuda` (they skip without a device, so a run that skips them all on a GPU
# machine means torch sees no GPU), and OUT/PERFORMANCE_cuda.md (OUT/stages_cuda.json keeps the numbers). The
# held-out benchmark sequences are ray cast into OUT/benchmark first unless WORK names a folder that holds them.
#
# Environment: PY (python with the package's requirements: open3d, small_gicp, pydantic, ...; default
# .venv/bin/python, else python3), DEVICE (default cuda), MAX_PAIRS (pairs per held-out sequence, default 40),
# ODOMETRY_FRAMES (default 20), FRAMES (frames per held-out sequence, default 100), WORK.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PY:-}" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
OUT=${1:-results/gpu_check}
DEVICE=${DEVICE:-cuda}
MAX_PAIRS=${MAX_PAIRS:-40}
ODOMETRY_FRAMES=${ODOMETRY_FRAMES:-20}
FRAMES=${FRAMES:-100}
WORK=${WORK:-$OUT/benchmark}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
mkdir -p "$OUT"

echo "== torch and CUDA"
"$PY" - <<'EOF'
import torch

print(f"torch {torch.__version__}, CUDA build {torch.version.cuda}, available {torch.cuda.is_available()}")
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"  cuda:{i} {p.name}, {p.total_memory / 2**30:.0f} GiB")
EOF
if [ "$DEVICE" = cuda ] && ! "$PY" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
  echo "gpu_check.sh: no CUDA device visible to $PY (DEVICE=cpu runs the script without one)" >&2
  exit 1
fi

echo "== CUDA tests (pytest -m cuda)"
rc=0
"$PY" -m pytest -q -m cuda -rs -p no:cacheprovider test || rc=$?
# 5: nothing collected; the tests ran or skipped otherwise.
if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then
  echo "== CUDA tests failed (exit $rc); the stage breakdown runs anyway"
fi

echo "== stage breakdown, hd2reg.device=$DEVICE"
"$PY" scripts/bench_registration.py --stages --set "hd2reg.device=$DEVICE" --work "$WORK" --frames "$FRAMES" \
  --max-pairs "$MAX_PAIRS" --odometry-frames "$ODOMETRY_FRAMES" --stages-json "$OUT/stages_$DEVICE.json" \
  --md "$OUT/PERFORMANCE_$DEVICE.md"
cat "$OUT/PERFORMANCE_$DEVICE.md"
exit "$([ "$rc" -eq 5 ] && echo 0 || echo "$rc")"
