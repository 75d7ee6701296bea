# The quick Goldfish study (README's main job): same agents and settings, 3 seeds and
# 150k steps per seed instead of 5 and 2.1M (about 2 minutes on 2 cores).
defaults: [goldfish_study]
study:
  seeds: 3
  steps: 150000
  eval_every: 10000
  early_steps: 15000         # the first 10% of the steps
