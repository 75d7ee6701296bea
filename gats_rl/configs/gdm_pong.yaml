# GDM + reward predictor on collected Pong frames (`gats-rl gdm train`). Sources: "A" = paper appendix "GDM Architecture and parameters", "choice" = ours.
defaults:
  - world_model: pong            # configs/world_model/pong.yaml: networks, losses, optimisers, sampler, batch size (residual + change weight 30 since issue 12; world_model=pong_paper for the paper's form)
seed: 0
device: cpu
train:
  iterations: 3000               # A: domain transfer trained "over approximately 3,000 training iterations"
guard:
  max_abs_wasserstein: 1000.0    # choice: spectral norm keeps the critic's estimate O(1); 1000 means it has blown up
  max_abs_critic_loss: 1000.0    # choice
  max_rollbacks: 3               # choice: then stop with an error
  lr_factor: 1.0                 # choice: learning rates x this after each rollback (1 = keep the paper's)
logger:
  backend: csv                   # torchrl.record.loggers (csv, tensorboard, wandb, mlflow)
  log_dir: runs
  exp_name: gdm_pong
  progress: true
  log_interval: 25               # choice: iterations between log rows (train means + fixed test batch)
  image_interval: 250            # choice: iterations between image grids
  test_sequences: 16             # choice: fixed held-out windows for test metrics and images
  image_sequences: 4             # choice: of which drawn in the grids (the paper shows four test images)
checkpoint:
  every_iterations: 250          # choice: iterations between checkpoints (each is also the rollback point)
