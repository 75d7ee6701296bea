# GATS (Algorithm 1) on Pong with the learned GDM + RP world model: Double DQN acting through a depth-H
# tree on the GDM. Full-length settings (GPU). Sources: "paper" = GATS paper, section 5 and appendix;
# "code" = the authors' public code where the paper is silent; "choice" = ours.
defaults:
  - dqn_pong
  - world_model: pong       # the GDM + RP of `gats-rl gdm train` (configs/world_model/pong.yaml: residual + change weight 30, issue 12; the paper's form: world_model=pong_paper)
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
  type: full                 # full: the paper's full tree (planner.depth) | uct: batched UCT (planner.uct), beyond the paper
  uct:                       # planner.type=uct: a budget of model calls spent where the values say (docs/planner.md)
    num_simulations: 20      # model calls per decision, at most (GATS-2 on 4 actions costs 20, GATS-4 340)
    max_depth: 10
    exploration: puct        # puct (TorchRL PUCTScore, softmax-of-Q prior) | ucb (TorchRL UCBScore) | ucb1 (Kocsis & Szepesvari)
    c: null                  # exploration constant (null: 1.25 for puct, sqrt(2) otherwise)
    prior_temperature: 1.0   # puct prior = softmax(Q / prior_temperature)
    backup: max              # max: Xi of the expanded sub-tree (exact once complete) | mean: classic UCT
    action_rule: max_value   # max_value | most_visited
dyna:
  enabled: false             # paper's Dyna-Q variants: leaves | random | greedy_path | eps_greedy_path | geometric
  strategy: leaves
  num: 4
  eps: 0.1
  p: 0.5
  buffer_size: 100000
  generated_fraction: 0.5
world_model:                 # + configs/world_model/pong.yaml (defaults above), as in `gats-rl gdm train`
  update_every: 16           # paper: GDM and RP updated every 16 decision steps (4x less often than Q)
  learning_starts: 50000     # choice: with the DQN's replay start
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
