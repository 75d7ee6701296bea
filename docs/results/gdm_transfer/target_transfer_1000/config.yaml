world_model:
  model:
    generator_channels:
    - 32
    - 32
    - 64
    - 128
    - 256
    - 512
    - 512
    generator_final_skip: false
    generator_output: residual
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
    change_weight: 30.0
    change_mask: target
    ghost_weight: 6
    change_threshold: 0.05
    pixel_clip: null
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
    type: uniform
    half_life: 100000
    power: null
    uniform_mix: 0.1
  batch_size: 32
  rp_transitions: all
  rp_class_shares:
  - 0.25
  - 0.5
  - 0.25
  rp_prior_correction: false
  autocast: null
  memory_format: channels_last
seed: 0
device: cpu
train:
  iterations: 3000
guard:
  max_abs_wasserstein: 1000.0
  max_abs_critic_loss: 1000.0
  max_rollbacks: 3
  lr_factor: 1.0
logger:
  backend: csv
  log_dir: runs
  exp_name: gdm_pong
  progress: true
  log_interval: 50
  image_interval: 0
  test_sequences: 16
  image_sequences: 4
checkpoint:
  every_iterations: 500
