seed: 0
device: cpu
env:
  name: Pong
  num_envs: 1
  atari:
    mode: null
    difficulty: null
    frame_skip: 4
    noop_max: 30
    sticky_actions: 0.0
    action_set: reduced
    fire_reset: false
    clip_rewards: true
    max_episode_frames: 108000
network:
  type: nature_cnn
  in_key: pixels
collector:
  total_frames: 3000
  frames_per_batch: 16
  init_random_frames: 1000
  num_workers: 1
exploration:
  eps_init: 1.0
  eps_end: 0.01
  annealing_frames: 2000
buffer:
  size: 10000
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
  learning_starts: 1000
  target_update: hard
  target_update_interval: 500
  tau: 0.005
  max_grad_norm: 10.0
eval:
  every_frames: 0
  episodes: 1
  eps: 0.05
  max_steps: 27000
logger:
  backend: csv
  log_dir: runs
  exp_name: gats_pong_cpu_short
  progress: true
checkpoint:
  every_frames: 1000
  save_buffer: false
planner:
  depth: 1
  model: gdm
  start_frames: 1000
  transposition_key: null
  chunk_size: 27
  max_tree_bytes: 1073741824
  model_dtype: null
dyna:
  enabled: false
  strategy: leaves
  num: 4
  eps: 0.1
  p: 0.5
  buffer_size: 100000
  generated_fraction: 0.5
gdm:
  update_every: 16
  learning_starts: 1000
  batch_size: 16
  model:
    generator_channels:
    - 32
    - 32
    - 64
    - 128
    - 256
    - 512
    - 512
    noise_dim: 100
    action_seq_len: 1
    critic_channels:
    - 64
    - 128
    - 256
    - 16
    critic_hidden:
    - 400
    - 18
    critic_power_iterations: 1
    rp_num_cells:
    - 32
    - 64
    - 64
    rp_hidden:
    - 256
  loss:
    rollout_steps: 3
    lambda_l1: 10
    lambda_l2: 90
    lambda_adv: 1.0
    detach_rollout: false
    rp_class_weights: null
  optim:
    generator:
      lr: 0.0001
      betas:
      - 0.5
      - 0.999
      weight_decay: 0.001
    critic:
      lr: 1.0e-05
      momentum: 0.9
      weight_decay: 0.1
    reward_predictor:
      lr: 0.0001
      betas:
      - 0.5
      - 0.999
      weight_decay: 0.0
  sampler:
    type: recency
    half_life: 100000
    power: null
    uniform_mix: 0.1
q_prime:
  enabled: false
  lr: 0.0001
  betas:
  - 0.5
  - 0.999
optimism:
  enabled: false
  c: 1.0
  w_scale: 1.0
