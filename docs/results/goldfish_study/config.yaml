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
  smooth: 50
  workers: 2
  engine: table
  early_steps: 100000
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
  progress: true
