# The quick Goldfish study (README's main job): same agents and settings, fewer seeds and steps.
defaults: [goldfish_study]
study:
  seeds: 3
  steps: 25000
  eval_every: 5000
  smooth: 20
