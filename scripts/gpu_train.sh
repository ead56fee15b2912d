#!/usr/bin/env bash
# Train the light LiDAR model on this machine's GPU(s), bounded to under 10 minutes: one command.
#
#   scripts/gpu_train.sh [OUT]                        # OUT defaults to runs/gpu_lidar (replaced)
#   PAIRS=400 LIMIT_S=300 scripts/gpu_train.sh runs/gpu_try
#
# One GPU: `hd2reg train --device cuda`. Several: `torchrun --standalone --nproc-per-node <GPUs> -m
# hd2reg_ros.cli train --device cuda` (NCCL, process LOCAL_RANK on cuda:LOCAL_RANK, one pair per GPU per optimiser
# step; hd2reg_ros/train/distributed.py and docs/TRAINING.md). The recipe is config/train_lidar.yaml with the run
# length and the DataLoader workers changed (OUT/recipe.yaml): pairs are ray cast and their pyramids built on
# the CPU, so a GPU needs several workers to be fed. The run stops at PAIRS pairs or after LIMIT_S seconds
# (whichever comes first; last.pt is written every 50 pairs, `hd2reg train ... --resume` continues it), then the
# script prints the losses, the validations and the throughput in pairs/s.
#
# Environment: PY (python with the package's requirements; default .venv/bin/python, else python3), CONFIG,
# PAIRS (default 1000, the shipped model's first stage), LIMIT_S (default 540), NGPU (default: all visible),
# WORKERS (DataLoader workers per process; default: the CPUs left after one per process, shared out), DEVICE
# (default cuda; DEVICE=cpu NGPU=2 runs the same script on CPU processes, a smoke test of the script itself).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PY:-}" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
OUT=${1:-runs/gpu_lidar}
CONFIG=${CONFIG:-config/train_lidar.yaml}
PAIRS=${PAIRS:-1000}
LIMIT_S=${LIMIT_S:-540}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

DEVICE=${DEVICE:-cuda}
if [ "$DEVICE" = cuda ]; then
  NGPU=${NGPU:-$("$PY" -c 'import torch; print(torch.cuda.device_count())')}
else
  NGPU=${NGPU:-1}
fi
if [ "$NGPU" -lt 1 ]; then
  echo "gpu_train.sh: no CUDA device visible to $PY (torch $("$PY" -c 'import torch; print(torch.__version__)'))" >&2
  exit 1
fi
CPUS=$(nproc)
WORKERS=${WORKERS:-$(( (CPUS - NGPU) / NGPU ))}
[ "$WORKERS" -ge 1 ] || WORKERS=1
# CPU threads of each training process (the loss's neighbour searches run on the CPU); torchrun would set 1.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}

rm -rf "$OUT"
mkdir -p "$OUT"
"$PY" - "$CONFIG" "$OUT/recipe.yaml" "$PAIRS" "$WORKERS" <<'EOF'
import sys

import yaml

from hd2reg_ros.config import load_train_config

src, dst, pairs, workers = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
with open(src, encoding="utf-8") as f:
    recipe = yaml.safe_load(f) or {}
recipe.setdefault("optim", {})["max_steps"] = pairs
recipe.setdefault("data", {})["num_workers"] = workers
with open(dst, "w", encoding="utf-8") as f:
    yaml.safe_dump(recipe, f)
load_train_config(dst)  # the derived recipe must still validate
EOF

TRAIN=(-m hd2reg_ros.cli train --config "$OUT/recipe.yaml" --out "$OUT" --device "$DEVICE")
if [ "$NGPU" -gt 1 ]; then
  CMD=("$PY" -m torch.distributed.run --standalone --nproc-per-node "$NGPU" "${TRAIN[@]}")
else
  CMD=("$PY" "${TRAIN[@]}")
fi
echo "== $NGPU process(es) on $DEVICE, $CPUS CPUs, $WORKERS DataLoader worker(s) per process, $PAIRS pairs or ${LIMIT_S} s"
echo "== ${CMD[*]}"
start=$(date +%s)
rc=0
timeout --signal=TERM --kill-after=30 "$LIMIT_S" "${CMD[@]}" || rc=$?
wall=$(( $(date +%s) - start ))
if [ "$rc" -eq 124 ]; then
  echo "== stopped by the ${LIMIT_S} s limit (resume: ${CMD[*]} --resume)"
elif [ "$rc" -ne 0 ]; then
  echo "== training failed (exit $rc)" >&2
  exit "$rc"
fi

"$PY" - "$OUT/train_log.jsonl" "$wall" "$NGPU" <<'EOF'
import json
import sys
from pathlib import Path

log, wall, ngpu = Path(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
records = [json.loads(line) for line in log.read_text(encoding="utf-8").splitlines()] if log.exists() else []
steps = [r for r in records if "total" in r]
if not steps:
    sys.exit("no training step was logged")
print("losses (every 50 pairs):")
next_mark = 0
for r in steps:
    if r["step"] >= next_mark or r is steps[-1]:
        print(f"  pair {r['step']:5d}  L {r['total']:.3f}  L_FH {r['circle_high']:.3f}  L_FL {r['circle_low']:.3f}"
              f"  L_O {r['overlap']:.3f}  recall {r['recall_high']:.3f}  w_det {r['w_det']:.0f}")
        next_mark = r["step"] + 50
for r in records:
    if "validation" in r:
        v = r["validation"]
        print(f"validation @ {v['step']}: rr {v.get('rr')}, inlier_ratio {v.get('inlier_ratio'):.3f}, "
              f"fmr {v.get('fmr')}, lr {v.get('lr'):.4g}")
# Steady state: after the first 20 pairs (workers starting, first worlds built), or a quarter of a short run.
warm = min(20, steps[-1]["step"] // 4)
steady = [r for r in steps if r["step"] - r.get("pairs", 1) >= warm]
pairs = sum(r.get("pairs", 1) for r in steady)
secs = sum(r["sec"] for r in steady)
print(f"throughput: {pairs / secs:.2f} pairs/s steady over {pairs} pairs ({ngpu} process(es)); "
      f"{steps[-1]['step']} pairs in {wall:.0f} s wall, start-up and validations included")
EOF
