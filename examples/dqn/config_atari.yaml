# DQN / Double DQN example on Atari (`python examples/dqn/main.py env.name=Pong`): the package preset
# dqn_pong_cpu_short (100k agent steps, checks the pipeline on a CPU; does not learn Pong). For the
# paper's length use the preset dqn_pong's values: `collector.total_frames=50000000 buffer.size=1000000 ...`.
defaults: [dqn_pong_cpu_short]
logger:
  backend: csv
  log_dir: runs/examples
  exp_name: dqn_pong
  progress: true
