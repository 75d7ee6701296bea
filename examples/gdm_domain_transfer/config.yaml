# The paper's GDM domain-transfer study (appendix "GDM Domain Adaptation"): a GDM + RP trained on
# Pong mode 0 / difficulty 0, then trained on 10k frames of mode 1 / difficulty 1 (a halved
# opponent paddle) for ~3,000 iterations, from the transferred weights and from re-initialised
# ones; "adapts in less than 3k samples": the transferred model also on 1k and 3k target frames.
# On a 2-core CPU: batch_size=32 (about 1.2 s an iteration at 2 threads, 65 min a run) from the kept
# source model, `source.run=` its joined folder (docs/results/gdm_pong_source/README.md); on a GPU `device=cuda`.
game: Pong
out_dir: runs/gdm_domain_transfer
seed: 0
device: cpu                  # cuda for the paper's length (benchmarks/gpu_gdm.sh)
autocast: null               # bfloat16: faster steps on GPUs and on CPUs with AMX (docs/benchmarks.md)
batch_size: null             # windows per GDM step; null: gdm_preset's (128, paper S5). The CPU runs of docs/gdm.md use 32,
                             # the batch the source model (docs/results/gdm_pong_source) was trained at: 4x fewer FLOPs per step
report_only: false           # true: train nothing; the figure, table and summary of the evaluations written so far
runs: null                   # the runs to train in this process (target_transfer, target_scratch, target_transfer_<N>);
                             # null: all. The others' evaluations written so far still go into the figure and table,
                             # so that two processes (or two sessions) can share the study
policy: tracker              # the frames' policy: the Pong tracker (eps 0.1) scores and concedes, so both reward classes occur; `random` for other games
source:                      # paper: the GDM trained on the default game
  mode: 0
  difficulty: 0
  frames: 100000             # paper: "100k frames" for the GDM
  test_frames: 10000
  iterations: 3000
  run: null                  # a finished `gats-rl gdm train` run dir to take the source weights from (its checkpoint.pt) instead of training them here
target:                      # paper: mode 1 / difficulty 1, 10k frames
  mode: 1
  difficulty: 1
  frames: 10000
  test_frames: 10000
  iterations: 3000           # paper: "approximately 3,000 training iterations"
  eval_every: 250            # iterations between evaluations on the target test set
  sample_sizes: [1000, 3000] # the transferred model also on the first N target frames ("less than 3k samples")
eval:                        # `gats-rl gdm eval` on the target test set at every evaluation
  steps: 8
  sequences: 256
gdm_preset: gdm_pong         # networks, losses, optimisers, sampler (gats_rl/configs/gdm_pong.yaml + world_model/pong.yaml)
gdm_overrides:               # key=value overrides of that preset, for every run
  - logger.log_interval=50
  - logger.image_interval=0
  - checkpoint.every_iterations=500
  - world_model.sampler.type=uniform     # a fixed offline data set: uniform sampling (see gdm_pong.yaml)
