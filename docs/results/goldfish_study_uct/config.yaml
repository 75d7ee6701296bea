seed: 0
study:
  agents:
  - dqn
  - uct-20-d10
  - uct-20-d20
  - uct-20-d50
  - uct-340-d10
  - uct-340-d20
  - uct-340-d50
  seeds: 5
  steps: 2100000
  eval_every: 10000
  early_steps: 100000
  smooth: 50
  workers: 2
  engine: table
  uct:
    exploration: puct
    c: null
    prior_temperature: 1.0
    backup: max
    action_rule: max_value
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
buffer:
  size: all
  batch_size: 64
updates:
  update_every: 4
  learning_starts: 5000
  target_update_steps: 10000
exploration:
  eps: 0.1
dyna:
  strategy: leaves
  num: 4
logger:
  progress: false
