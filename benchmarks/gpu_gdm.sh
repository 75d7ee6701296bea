#!/usr/bin/env bash
# GPU check of the GDM (not yet run: no device has been lent to this project's sessions so far).
#   1. benchmarks/gdm.py on CUDA: inference samples/s, the training-step variants, peak GPU memory.
#   2. The paper's domain-transfer study at full length (examples/gdm_domain_transfer: 100k + 10k
#      source frames, 10k + 2k target frames, 3 x 3,000 iterations at batch 128, bf16 autocast).
# One call is capped at 10 minutes: the study stops at TIME_BUDGET_S and resumes from its
# checkpoints (every 500 iterations) when the script is run again on the same warm machine.
# Collecting the 122k frames is CPU work (~2 min). Results are copied to $OUT (8 files at most).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-benchmarks/results}"
RUN_DIR="${RUN_DIR:-runs/gdm_domain_transfer_gpu}"
TIME_BUDGET_S="${TIME_BUDGET_S:-480}"
mkdir -p "$OUT_DIR"
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))"
mkdir -p "$RUN_DIR"
# $OUT is emptied before every device call: the benchmark's copy under $RUN_DIR says it ran.
if [ ! -f "$RUN_DIR/gdm_gpu.json" ] && [ "${SKIP_BENCH:-0}" != 1 ]; then
  echo "== benchmarks/gdm.py --device cuda"
  python benchmarks/gdm.py --device cuda --batches 1 9 27 81 243 729 --train-repeats 5 --out "$RUN_DIR/gdm_gpu.json"
fi
[ -f "$RUN_DIR/gdm_gpu.json" ] && cp "$RUN_DIR/gdm_gpu.json" "$OUT_DIR/"
echo "== domain transfer (stops after ${TIME_BUDGET_S}s; run again to resume)"
set +e
timeout --signal=INT "$TIME_BUDGET_S" python examples/gdm_domain_transfer/main.py out_dir="$RUN_DIR" device=cuda \
  autocast=bfloat16
rc=$?
set -e
for f in "$RUN_DIR/curves.png" "$RUN_DIR/summary.json"; do [ -f "$f" ] && cp "$f" "$OUT_DIR/"; done
for run in target_transfer target_scratch; do
  last=$(ls "$RUN_DIR/$run/images/"*.png 2>/dev/null | tail -n 1 || true)
  [ -n "$last" ] && cp "$last" "$OUT_DIR/${run}_frames.png"
done
for run in source target_transfer target_scratch; do
  [ -f "$RUN_DIR/$run/summary.json" ] && cp "$RUN_DIR/$run/summary.json" "$OUT_DIR/${run}_summary.json"
done
echo "domain transfer exit status $rc (124: stopped at the time budget; run again to resume)"
[ "$rc" = 0 ] || [ "$rc" = 124 ] || exit "$rc"
