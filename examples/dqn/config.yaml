# DQN / Double DQN example (examples/dqn/main.py) on the Goldfish gridworld: the package preset
# dqn_goldfish (gats_rl/configs/dqn_goldfish.yaml, the same sections and keys), shortened to about 20 s
# on 2 CPU cores. Any key can be overridden on the command line: `loss.double_dqn=false`.
# `env.name=Pong` (or another Atari game) reads config_atari.yaml instead.
defaults: [dqn_goldfish]
collector:
  total_frames: 30000
exploration:
  annealing_frames: 15000
eval:
  every_frames: 10000
logger:
  backend: csv               # torchrl.record.loggers: csv | tensorboard | wandb | mlflow
  log_dir: runs/examples     # one folder per run: <log_dir>/DQN_<exp_name>_<uuid>_<date>/scalars/*.csv
  exp_name: dqn_goldfish
  progress: true             # tqdm bar
