# GATS example on Pong with the learned world model (`python examples/gats/main.py planner.model=gdm`):
# the package preset gats_pong_cpu_short (GATS-1 on the GDM + RP of configs/world_model/pong.yaml, learned
# online every 16 frames; 3,000 frames, ~5 min on 2 CPU cores: runs every phase, does not learn Pong), with Q' and
# Wasserstein optimism switched on so that all five phases of Algorithm 1 run.
defaults: [gats_pong_cpu_short]
planner:
  model: gdm
q_prime:
  enabled: true              # Q' bootstraps the leaves (paper appendix "Q function on generated frames")
optimism:
  enabled: true              # bonus network C and argmax Xi + C instead of epsilon-greedy (paper section 4)
logger:
  backend: csv
  log_dir: runs/examples
  exp_name: gats_pong
  progress: true
