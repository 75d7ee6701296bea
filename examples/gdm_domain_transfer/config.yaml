# The paper's GDM domain-transfer study (appendix "GDM domain adaptation"): train GDM + RP on Pong
# mode 0 / difficulty 0, then on 10k frames of mode 1 / difficulty 1, from the transferred
# weights vs from re-initialised weights, ~3,000 iterations, train and test L1/L2 curves.
# Full length needs a GPU (one full-width iteration at batch 128 is ~10 s on a 2-core CPU).
game: Pong
out_dir: runs/gdm_domain_transfer
seed: 0
device: cpu                  # cuda for the paper's length (benchmarks/gpu_gdm.sh)
autocast: null               # bfloat16: 2x faster steps on GPUs and on CPUs with AMX (docs/benchmarks.md)
source:                      # paper: the GDM trained on the default game
  mode: 0
  difficulty: 0
  frames: 100000             # paper: "100k frames" for the GDM
  test_frames: 10000
  iterations: 3000
target:                      # paper: mode 1 / difficulty 1, 10k frames
  mode: 1
  difficulty: 1
  frames: 10000
  test_frames: 2000
  iterations: 3000           # paper: "approximately 3,000 training iterations"
gdm_preset: gdm_pong         # networks, losses, optimisers, sampler (gats_rl/configs/gdm_pong.yaml + world_model/pong.yaml)
gdm_overrides:               # key=value overrides of that preset, for both phases
  - logger.log_interval=50
  - logger.image_interval=0
  - checkpoint.every_iterations=500
  - world_model.sampler.type=uniform     # a fixed offline data set: uniform sampling (see gdm_pong.yaml)
