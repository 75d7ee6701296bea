# The quick Goldfish study (README's main job): same agents and settings, 3 seeds and
# 150k steps per seed instead of 5 and 2.1M (139 s on the 2-core dev machine, 2026-12-22).
defaults: [goldfish_study]
study:
  seeds: 3
  steps: 150000
  eval_every: 10000
  early_steps: 15000         # the first 10% of the steps
