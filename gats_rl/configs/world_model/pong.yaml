# The GATS world model for Pong: GDM generator + Wasserstein critic + reward predictor, their losses,
# optimisers, sampler and batch. One definition shared by `gats-rl gdm train` (preset gdm_pong) and the GATS
# loop (preset gats_pong), which load it with `defaults: [world_model: pong]`.
# Sources: "A" = paper appendix "GDM Architecture and parameters", "S5" = paper section 5 (GATS experiments),
# "choice" = ours. The GDM form (generator_output, change_weight) is the winner of the issue-12 ablation on Pong
# (docs/gdm.md), with the ghost weight of the 3,000-iteration runs; the paper's literal form is one key away: `world_model=pong_paper` (configs/world_model/pong_paper.yaml).
model:
  generator_channels: [32, 32, 64, 128, 256, 512, 512]  # A: encoder widths (decoder mirrors them); tests use [8, 8, 16, 16, 32, 32, 32]
  generator_final_skip: false  # A: "the last layer of decoder is not concatenated"; true = pix2pix's outermost skip (42x42) too
  generator_output: residual     # beyond A (issue 12 ablation, docs/gdm.md): the change added to the last frame, zero-initialised, so it starts as copy-last (DIAMOND, Delta-IRIS); A draws the frame itself: `frame`, or world_model=pong_paper; `gated` (issue 28, not yet trained on Pong): last + a per-pixel gate x the change
  noise_dim: 100                 # A: Gaussian noise of dimension 100
  action_seq_len: 1              # choice: A conditions on "the action sequence" without its length; 1 = the action at the last frame
  critic_channels: [64, 128, 256, 16]  # A: SN-conv widths, kernels 8, 4, 4, 3
  critic_hidden: [400, 18]       # A: two fully connected layers of 400 and 18
  critic_power_iterations: 1     # choice: spectral-norm power iterations per forward (torch's default; enough for SGD lr 1e-5)
  rp_num_cells: [32, 64, 64]     # choice: A gives no RP architecture; Nature-DQN conv widths
  rp_hidden: [256]               # choice
loss:
  rollout_steps: 3               # A: trained on its own samples "for depth of three"
  lambda_l1: 10                  # A: "10*L1 + 90*L2"; the authors' released code used 50 / 50
  lambda_l2: 90
  lambda_adv: 1.0                # A: plain W-GAN generator term
  detach_rollout: false          # choice: gradient flows through generated frames (the multi-step loss)
  change_weight: 30.0            # beyond A (issue 12 ablation): pixels that change from the last frame weigh 30x in L1/L2 (~13% of the pixel loss on Pong); A: 1 (unweighted)
  change_mask: target            # beyond A: which pixels weigh change_weight: `target` (those the truth changes) or `either` (truth or prediction; no reward for ghost changes, docs/gdm.md; with ghost_weight: null)
  ghost_weight: 6                # beyond A (issue 12, docs/gdm.md): a ghost change (the prediction changes a pixel the truth keeps) weighs 6; at 3,000 iterations on Pong the only form below copy-last on the whole frame at steps 1-8 that keeps the ball (81-96% drawn); null = 1 with `target` (specks), change_weight with `either` (the ball fades)
  change_threshold: 0.05         # what counts as changed (in [-1, 1]; about 6 grey levels): for change_weight and the changed-pixel metrics
  pixel_clip: null               # A: unclipped; c = SimPLe's relu(|e| - c) per pixel (tensor2tensor; 0.03 in the PyTorch port)
  rp_class_weights: null         # choice: plain cross-entropy; e.g. [10, 1, 10] to up-weight the rare reward events
optim:
  generator: {lr: 1.0e-4, betas: [0.5, 0.999], weight_decay: 1.0e-3}   # A: Adam
  critic: {lr: 1.0e-5, momentum: 0.9, weight_decay: 0.1}               # A: SGD
  reward_predictor: {lr: 1.0e-4, betas: [0.5, 0.999], weight_decay: 0.0}  # choice: A gives none; the generator's Adam without decay
sampler:
  type: recency                  # S5: "prioritized weighted mini-batches (more weight on recent samples)"; `uniform` is the paper's ablation (its Fig. "sampling uniformly"), and the natural choice for a fixed offline data set
  half_life: 100000              # choice: weight halves every 100k writes (the paper gives no weights)
  power: null                    # choice: alternative heavy-tailed weights (1 + age)^-power instead of half_life
  uniform_mix: 0.1               # choice: 10% of the probability spread uniformly so old data stays in play
batch_size: 128                  # S5: mini-batches of size 128
rp_transitions: all              # choice: the RP trains on all k transitions of each window (`first`: one per window)
rp_class_shares: [0.25, 0.5, 0.25]  # beyond S5 (issue 12, docs/gdm.md): the RP draws its own transitions, a quarter from each event class (a Pong point is ~1 transition in 120; on the GDM's windows it never left "always 0"); null = S5: the RP trains on the GDM's mini-batches
rp_prior_correction: false       # choice: true adds log(drawn share / data share) to the logits in the loss (logit adjustment, Menon et al. 2021) to keep the data's priors; at 1,500 iterations on Pong it learned far less (docs/gdm.md)
autocast: null                   # choice: null = float32; bfloat16 = torch.autocast (2x faster steps on CPUs with AMX/AVX-512 BF16, docs/benchmarks.md)
memory_format: channels_last     # choice (no numerical effect beyond float rounding): the networks' weights in channels-last layout, oneDNN's own; a step 1.11x faster on the AVX2 EPYC (benchmarks/gdm_profile.py, docs/benchmarks.md); contiguous = PyTorch's default layout
