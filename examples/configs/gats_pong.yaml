# GATS (Algorithm 1) on Pong with the learned GDM + RP world model: Double DQN acting through a depth-H
# tree on the GDM. Full-length settings (GPU). Sources: "paper" = GATS paper, section 5 and appendix;
# "code" = the authors' public code where the paper is silent; "choice" = ours.
base: dqn_pong
env:
  num_envs: 1                # sequences for the GDM need one env's frames in time order
  atari:
    action_set: reduced      # paper's Pong tables: stay / up / down (3 actions: 3^H leaves)
planner:
  depth: 1                   # paper: depths up to 5 on Atari; GATS-1 is the cheapest
  model: gdm                 # the learned generator + reward predictor (GATSWorldModelEnv)
  start_frames: 50000        # code: planning switched on after a warm-up (here: with learning)
  transposition_key: null    # frames are not hashable states
  chunk_size: 27             # issue probe: chunks of 27 halved a 1,296-node level on CPU
  max_tree_bytes: 1073741824
  model_dtype: null          # bfloat16 on a recent GPU / CPU: 2-3x faster generator
dyna:
  enabled: false             # paper's Dyna-Q variants: leaves | random | greedy_path | eps_greedy_path | geometric
  strategy: leaves
  num: 4
  eps: 0.1
  p: 0.5
  buffer_size: 100000
  generated_fraction: 0.5
gdm:
  update_every: 16           # paper: GDM and RP updated every 16 decision steps (4x less often than Q)
  learning_starts: 50000     # choice: with the DQN's replay start
  batch_size: 128            # paper: mini-batches of size 128
  autocast: null             # choice: null = float32; bfloat16 halves the GDM update on CPUs with AMX (docs/benchmarks.md)
  model:
    generator_channels: [32, 32, 64, 128, 256, 512, 512]  # paper appendix
    generator_final_skip: false  # A: "the last layer of decoder is not concatenated"; true = pix2pix's outermost skip (42x42) too
    noise_dim: 100           # paper appendix
    action_seq_len: 1        # choice
    critic_channels: [64, 128, 256, 16]  # paper appendix
    critic_hidden: [400, 18] # paper appendix
    critic_power_iterations: 1
    rp_num_cells: [32, 64, 64]   # choice: the paper gives no RP architecture
    rp_hidden: [256]
  loss:
    rollout_steps: 3         # paper appendix: trained on its own samples for 3 steps
    lambda_l1: 10            # paper: 10 L1 + 90 L2 (authors' code: 50 / 50)
    lambda_l2: 90
    lambda_adv: 1.0
    detach_rollout: false
    rp_class_weights: null
  optim:
    generator: {lr: 1.0e-4, betas: [0.5, 0.999], weight_decay: 1.0e-3}   # paper appendix
    critic: {lr: 1.0e-5, momentum: 0.9, weight_decay: 0.1}               # paper appendix
    reward_predictor: {lr: 1.0e-4, betas: [0.5, 0.999], weight_decay: 0.0}  # choice
  sampler:
    type: recency            # paper: "prioritized weighted mini-batches (more weight on recent samples)"
    half_life: 100000        # choice
    power: null
    uniform_mix: 0.1         # choice
logger:
  exp_name: gats_pong
q_prime:
  enabled: false             # paper appendix: Q' trained on generated frames to match Q on real ones
  lr: 1.0e-4                 # paper appendix: Adam lr 1e-4
  betas: [0.5, 0.999]        # paper appendix
optimism:
  enabled: false             # paper section 4: Wasserstein optimism instead of epsilon-greedy
  c: 1.0                     # paper: scaling factor c (value not given; choice)
  w_scale: 1.0               # choice: critic gap at which the bonus saturates at c (see gats_rl/planners/optimism.py)
