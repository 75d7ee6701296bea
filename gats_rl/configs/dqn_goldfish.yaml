# DQN on the paper's Goldfish-and-gold-bucket gridworld (10x10, sharks on the last row).
# The README's default job: a few minutes on 2 CPU cores.
# Frames are env steps summed over the batch of fish.
seed: 0
device: cpu
env:
  name: goldfish
  num_envs: 16               # fish stepped together as one batch
  action_encoding: categorical
  goldfish:                  # the layout of the authors' public notebook
    width: 10
    height: 10
    start: [0, 0]
    bucket: [9, 0]
    sharks: null             # null = every cell of the last row (y = height - 1)
    step_cost: 0.05          # paper: "cost of living is 0.05"
    max_steps: 100           # paper: "maximum length of 100 steps"
network:
  type: mlp                  # on the (x, y) position scaled to [0, 1]
  num_cells: [50]            # authors' notebook: 2 -> 50 -> 4
  activation: relu
collector:
  total_frames: 200000
  frames_per_batch: 64
  init_random_frames: 2000   # uniform-random actions before learning starts
  num_workers: 1
  backend: direct            # direct (this process) | process (TorchRL multi-process workers) | ray (Ray actors, pip install -e '.[ray]')
  sync_every: 1              # send the learner's weights to the workers every this many batches
  worker_threads: 1          # intra-op threads per worker (OMP_NUM_THREADS inside workers)
  pin_workers: false         # choice: pin worker i to its own core(s) (Linux; process/ray backends)
  log_checksum: false        # write "policy_checksum" (sum of the acting policy's weights) into each transition
  ray:
    address: null            # null: start a local cluster; "auto" or "ray://host:10001": join an existing one
    num_cpus: null           # CPUs of a local cluster (null: all)
    num_cpus_per_worker: 1
    memory_per_worker_gb: 2
    include_dashboard: false
    connect_timeout_s: 300   # how long the learner waits for the actors to join the weight sync (TorchRL: 60 s)
exploration:
  eps_init: 1.0
  eps_end: 0.05
  annealing_frames: 50000
buffer:
  size: 100000
  batch_size: 64
  storage: tensor
  scratch_dir: null
loss:
  gamma: 0.99                # paper: "the discount factor is 0.99"
  double_dqn: true
  loss_function: smooth_l1   # Huber = TD-error clipping to +-1
optim:
  name: adam
  lr: 0.001
updates:
  update_every: 4            # env steps per gradient update
  learning_starts: 2000
  target_update: hard
  target_update_interval: 500   # gradient updates between target syncs
  tau: 0.005                 # used when target_update: soft
  max_grad_norm: 10.0
eval:
  every_frames: 20000
  episodes: 8
  eps: 0.0
  max_steps: 200
logger:
  backend: csv               # csv | tensorboard (pip install tensorboard) | null
  log_dir: runs
  exp_name: dqn_goldfish
  progress: true
checkpoint:
  every_frames: 50000
  save_buffer: true          # a few MB for Goldfish: a resumed run keeps its replay memory (docs/reliability.md)
