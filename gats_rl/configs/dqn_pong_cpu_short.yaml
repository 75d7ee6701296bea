# A short Double DQN Pong run for a CPU (100k agent steps): checks the pipeline end to end, does not learn Pong.
defaults: [dqn_pong]
env:
  num_envs: 2                # ALE's threaded vector backend
collector:
  total_frames: 100000
  init_random_frames: 10000
exploration:
  annealing_frames: 50000
buffer:
  size: 100000
updates:
  learning_starts: 10000
  target_update_interval: 2000
eval:
  every_frames: 50000
  episodes: 2
  eps: 0.05
checkpoint:
  every_frames: 50000
  save_buffer: false         # 3.3 GB per checkpoint at 100k Pong transitions; a resume warns that the buffer starts empty
logger:
  exp_name: dqn_pong_cpu_short
