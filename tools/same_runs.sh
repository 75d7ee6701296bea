#!/usr/bin/env bash
# The "no behaviour change" check of a refactor: runs four short jobs with the gats_rl of
# CODE_DIR (default: this checkout) into OUT_DIR, so that two trees' outputs can be
# compared file by file with tools/compare_runs.py.
#
#   bash tools/same_runs.sh OUT_DIR [CODE_DIR] [JOBS]     # JOBS: any of dqn gats study gdm (default: all)
#
# One intra-op thread, so that the floating-point sums are the same from run to run.
set -euo pipefail
out=$(realpath -m "$1")
code=$(realpath "${2:-$(dirname "$0")/..}")
jobs=${3:-"dqn gats study gdm"}
mkdir -p "$out"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH="$code" PYTHONHASHSEED=0
run() { python -c "import sys; from gats_rl.cli import main; sys.exit(main(sys.argv[1:]))" "$@"; }
cd "$out"
for job in $jobs; do
  rm -rf "$out/$job"
  t0=$(date +%s)
  case $job in
    dqn)   # Double DQN on Goldfish, short: evaluations and a checkpoint inside the run
      run dqn --run-dir "$out/dqn" collector.total_frames=24000 eval.every_frames=8000 checkpoint.every_frames=10000 \
        logger.progress=false ;;
    gats)  # GATS-1 on Pong with the learned GDM + RP, Dyna-Q, Q' and optimism, short
      run gats --preset gats_pong_cpu_short --run-dir "$out/gats" collector.total_frames=1320 \
        collector.init_random_frames=1000 updates.learning_starts=1000 planner.start_frames=1000 \
        world_model.learning_starts=1000 world_model.batch_size=4 world_model.update_every=32 \
        dyna.enabled=true optimism.enabled=true q_prime.enabled=true eval.every_frames=1200 eval.max_steps=50 \
        logger.progress=false ;;
    study) # the quick Goldfish study (the README's main job)
      run goldfish --out "$out/study" logger.progress=false ;;
    gdm)   # a short gdm train on freshly collected Pong frames
      rm -rf "$out/gdm_data"
      run collect --game Pong --frames 600 --out "$out/gdm_data/train" --seed 1 >/dev/null
      run collect --game Pong --frames 300 --out "$out/gdm_data/test" --seed 2 >/dev/null
      run gdm train --data "$out/gdm_data/train" --test-data "$out/gdm_data/test" --run-dir "$out/gdm" \
        train.iterations=30 world_model.batch_size=4 logger.log_interval=5 logger.image_interval=15 \
        checkpoint.every_iterations=10 logger.progress=false ;;
    *) echo "unknown job $job (dqn gats study gdm)" >&2; exit 2 ;;
  esac > "$out/$job.log" 2>&1 || { echo "$job failed: see $out/$job.log" >&2; tail -20 "$out/$job.log" >&2; exit 1; }
  echo "$job: $(( $(date +%s) - t0 )) s"
done
