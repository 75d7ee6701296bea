seed: 0
study:
  agents:
  - dqn
  - gats-1
  - gats-2
  - gats-4
  - gats-10
  - gats-1+dyna
  - gats-2+dyna
  seeds: 5
  steps: 2100000
  eval_every: 10000
  early_steps: 100000
  smooth: 50
  workers: 2
  engine: compiled
  dtype: float32
  form:
    loss_reduction: mean
    replay: aligned
    target_init: copy
    planner_reward: model
    planner_terminal_stop: true
    planner_y_clamp: grid
    tie_break: first
  checkpoint_every: 250000
  init_q_offset: 0.0
planner:
  model: exact
  uct:
    exploration: puct
    c: null
    prior_temperature: 1.0
    backup: max
    action_rule: max_value
    num_simulations: 20
    max_depth: 10
  start_frames: 0
  chunk_size: null
  max_tree_bytes: 1073741824
  model_dtype: null
  type: full
  transposition_key: null
env:
  name: goldfish
  goldfish:
    width: 10
    height: 10
    start:
    - 0
    - 0
    bucket:
    - 9
    - 0
    sharks: null
    step_cost: 0.05
    max_steps: 100
    observation: raw
    reward_on: arrival
    action_order:
    - up
    - down
    - left
    - right
network:
  type: mlp
  num_cells:
  - 50
optim:
  name: sgd
  lr: 0.0001
  momentum: 0.9
loss:
  gamma: 0.99
  double_dqn: false
  loss_function: smooth_l1
buffer:
  size: all
  batch_size: 64
  storage: tensor
  scratch_dir: null
updates:
  update_every: 4
  learning_starts: 5000
  target_update_steps: 10000
  target_update: hard
  max_grad_norm: null
exploration:
  eps: 0.1
dyna:
  strategy: leaves
  num: 4
  enabled: false
  eps: 0.1
  p: 0.5
  buffer_size: 100000
  generated_fraction: 0.5
logger:
  progress: false
  backend: csv
device: null
