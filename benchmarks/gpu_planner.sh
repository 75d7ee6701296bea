#!/usr/bin/env bash
# One-command GPU check of the planner (under 5 minutes on an H100): decisions/s and latency
# for depth 1-4 with 3 and 6 actions, timed with CUDA events, in fp32, bf16 autocast and
# torch.compile. Results land in $OUT (or benchmarks/results/) as JSON; the tables go to stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-benchmarks/results}"
mkdir -p "$OUT_DIR"
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))"
common=(--device cuda --repeats 5 --node-budget-s 10)
echo "== fp32, whole levels"; python benchmarks/planner.py "${common[@]}" --chunk 0 --out "$OUT_DIR/planner_gpu_fp32.json"
echo "== bf16 autocast, whole levels"; python benchmarks/planner.py "${common[@]}" --chunk 0 --bf16 --out "$OUT_DIR/planner_gpu_bf16.json"
echo "== bf16 + torch.compile"; python benchmarks/planner.py "${common[@]}" --chunk 0 --bf16 --compile --depths 2 4 --out "$OUT_DIR/planner_gpu_bf16_compile.json"
