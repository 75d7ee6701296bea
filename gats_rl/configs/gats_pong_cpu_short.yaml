# A short GATS-1 Pong run for a CPU: the whole loop end to end (planning on the GDM, GDM + RP updates,
# Double DQN); it does not learn Pong. Smaller GDM batches keep an update at a few seconds on 2 cores.
defaults: [gats_pong]
collector:
  total_frames: 3000
  init_random_frames: 1000
exploration:
  annealing_frames: 2000
buffer:
  size: 10000
updates:
  learning_starts: 1000
  target_update_interval: 500
planner:
  start_frames: 1000
world_model:
  learning_starts: 1000
  batch_size: 16             # paper: 128 (about 11 s per update here at full width)
eval:
  every_frames: 0
  episodes: 1
checkpoint:
  every_frames: 1000
  save_buffer: false         # GBs of frames per checkpoint; a resume warns that the buffer starts empty
logger:
  exp_name: gats_pong_cpu_short
