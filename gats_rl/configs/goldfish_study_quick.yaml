# The quick Goldfish study (README's main job): same agents and settings, 3 seeds and
# 500k steps per seed instead of 5 and 2.1M (long enough for DQN to learn the bucket).
defaults: [goldfish_study]
study:
  seeds: 3
  steps: 500000
  eval_every: 10000
  early_steps: 50000         # the first 10% of the steps
