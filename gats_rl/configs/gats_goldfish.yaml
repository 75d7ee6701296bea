# GATS with the true model on the Goldfish gridworld, one agent through the TorchRL Collector loop (the study of several agents side by side is `gats-rl goldfish`, preset goldfish_study).
defaults: [dqn_goldfish]
planner:
  depth: 2                   # paper's study: 1, 2, 4, 10 (0 = plain DQN)
  model: exact               # the exact model, as the paper gives GATS in this study
  transposition_key: position  # merge equal grid cells per level (exact; needed for depth 10)
  chunk_size: null
  max_tree_bytes: 1073741824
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
  enabled: false             # GATS + Dyna-Q: generated transitions into a second buffer
  strategy: leaves           # leaves | random | greedy_path | eps_greedy_path | geometric (paper's table)
  num: 4                     # transitions per decision (leaves, random, geometric)
  eps: 0.1                   # eps_greedy_path
  p: 0.5                     # geometric: P(depth d) ∝ (1-p)^d
  buffer_size: 100000
  generated_fraction: 0.5    # share of each update batch drawn from generated transitions
logger:
  exp_name: gats_goldfish
