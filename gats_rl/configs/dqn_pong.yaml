# Double DQN on Pong, full length (needs a GPU). Sources: Mnih et al. 2015 (Nature, Extended Data Table 1), van Hasselt et al. 2016.
# Frames are agent steps summed over envs; one step = 4 emulator frames (frame skip 4).
seed: 0
device: cpu                  # cuda on a GPU machine
env:
  name: Pong
  num_envs: 1                # Mnih: one actor; 2+ uses ALE's threaded vector backend
  atari:
    mode: null               # null = the ROM's default; domain-transfer studies use mode 1 / difficulty 1
    difficulty: null
    frame_skip: 4            # Mnih: action repeat 4, max over the last 2 frames
    noop_max: 30             # Mnih: no-op max 30
    sticky_actions: 0.0      # paper: 0; Machado et al. 2018 recommend 0.25
    action_set: minimal      # "reduced" = stay/up/down, as in the GATS paper's Pong tables
    fire_reset: false
    clip_rewards: true       # Mnih: rewards clipped to {-1, 0, 1}; the raw return is logged too
    num_threads: null        # choice: the `vector` backend's emulator threads; null = one per usable core (in a collector worker: collector.worker_threads)
    pin_threads: false       # choice: pin those threads, one core each (0.84 against 0.69 of ale-py's loop at 8 envs on 2 cores: docs/benchmarks.md)
    max_episode_frames: 108000   # 30 minutes of emulator frames
network:
  type: nature_cnn           # Mnih: 32x8x8/4, 64x4x4/2, 64x3x3/1, 512 hidden
  in_key: pixels
collector:
  total_frames: 50000000     # Mnih: 200M emulator frames = 50M agent steps
  frames_per_batch: 16
  init_random_frames: 50000  # Mnih: replay start size 50,000 (uniform random policy)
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
  eps_init: 1.0              # Mnih: initial exploration 1
  eps_end: 0.01              # van Hasselt 2016 (tuned): 0.01 (Mnih: 0.1)
  annealing_frames: 1000000  # Mnih: final exploration frame 1,000,000
buffer:
  size: 1000000              # Mnih: replay memory 1,000,000
  batch_size: 32             # Mnih: minibatch 32
  storage: memmap            # uint8, on disk; 5 frames per transition (see gats_rl/data/replay.py)
  scratch_dir: null          # null = <run_dir>/buffer_storage
loss:
  gamma: 0.99                # Mnih: discount 0.99
  double_dqn: true           # van Hasselt 2016
  loss_function: smooth_l1   # Mnih: TD error clipped to [-1, 1] = Huber loss
optim:
  name: rmsprop              # Mnih: RMSProp, lr 0.00025, squared-gradient momentum 0.95, min squared gradient 0.01
  lr: 0.00025
  alpha: 0.95
  eps: 0.01
  centered: true
updates:
  update_every: 4            # Mnih: update frequency 4 actions
  learning_starts: 50000
  target_update: hard
  target_update_interval: 10000  # Mnih: C = 10,000 parameter updates (van Hasselt tuned: 30,000)
  tau: 0.005
  max_grad_norm: 10.0
eval:
  every_frames: 250000       # Mnih evaluated every 250k steps
  episodes: 4
  eps: 0.05                  # Mnih: evaluation epsilon 0.05 (van Hasselt tuned: 0.001)
  max_steps: 27000           # 108,000 emulator frames
logger:
  backend: csv
  log_dir: runs
  exp_name: dqn_pong
  progress: true
checkpoint:
  every_frames: 250000
  save_buffer: true          # so that --resume continues with the same replay memory
