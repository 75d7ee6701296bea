# GATS example (examples/gats/main.py), Algorithm 1 on the Goldfish gridworld: Double DQN acting through a
# depth-2 tree search on the exact model (planner.model: exact), as in the paper's Goldfish study. The package
# preset gats_goldfish (gats_rl/configs/gats_goldfish.yaml: the same sections and keys), shortened to a run of
# about 30 s on 2 CPU cores. Override any key on the command line: `planner.depth=4 dyna.enabled=true`.
# With the exact model there is no world model to learn, so the world-model, Q' and bonus phases are idle;
# `planner.model=gdm` reads config_gdm.yaml instead (Pong + the learned GDM, every phase active).
defaults: [gats_goldfish]
planner:
  model: exact
  depth: 2
collector:
  total_frames: 30000
exploration:
  annealing_frames: 15000
eval:
  every_frames: 10000
logger:
  backend: csv               # torchrl.record.loggers: csv | tensorboard | wandb | mlflow
  log_dir: runs/examples     # one folder per run: <log_dir>/GATS_<exp_name>_<uuid>_<date>/scalars/*.csv
  exp_name: gats_goldfish
  progress: true
