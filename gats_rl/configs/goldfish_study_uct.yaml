# The depth question (issue 14; beyond the paper): UCT at the model-call budgets of GATS-2
# and GATS-4 (20 and 340 calls per decision) with max depths 10, 20 and 50, next to DQN
# and the full trees of the same cost, at the notebook's settings (goldfish_study).
# `gats-rl goldfish --preset goldfish_study_uct`; UCT runs by table (pip install -e '.[study]'
# compiles it with numba; without numba it is plain Python and far slower).
defaults: [goldfish_study]
study:
  agents: [dqn, gats-2, gats-4, uct-20-d10, uct-20-d20, uct-20-d50, uct-340-d10, uct-340-d20, uct-340-d50]
