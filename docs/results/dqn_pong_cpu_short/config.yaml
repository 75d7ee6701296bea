seed: 0
device: cpu
env:
  name: Pong
  num_envs: 2
  atari:
    mode: null
    difficulty: null
    frame_skip: 4
    noop_max: 30
    sticky_actions: 0.0
    action_set: minimal
    fire_reset: false
    clip_rewards: true
    max_episode_frames: 108000
network:
  type: nature_cnn
  in_key: pixels
collector:
  total_frames: 100000
  frames_per_batch: 16
  init_random_frames: 10000
  num_workers: 1
exploration:
  eps_init: 1.0
  eps_end: 0.01
  annealing_frames: 50000
buffer:
  size: 100000
  batch_size: 32
  storage: memmap
  scratch_dir: null
loss:
  gamma: 0.99
  double_dqn: true
  loss_function: smooth_l1
optim:
  name: rmsprop
  lr: 0.00025
  alpha: 0.95
  eps: 0.01
  centered: true
updates:
  update_every: 4
  learning_starts: 10000
  target_update: hard
  target_update_interval: 2000
  tau: 0.005
  max_grad_norm: 10.0
eval:
  every_frames: 50000
  episodes: 2
  eps: 0.05
  max_steps: 27000
logger:
  backend: csv
  log_dir: runs
  exp_name: dqn_pong_cpu_short
  progress: true
checkpoint:
  every_frames: 50000
  save_buffer: false
