# The paper's literal GDM form for Pong: `world_model=pong_paper` on the command line of `gats-rl gdm train`
# or `gats-rl gats` (presets gdm_pong, gats_pong). Everything else as in pong.yaml.
# Sources: "A" = paper appendix "GDM Architecture and parameters", "S5" = paper section 5.
defaults: [pong]
model:
  generator_output: frame        # A: the generator draws the next frame itself
  generator_final_skip: false    # A: "the last layer of decoder is not concatenated"
loss:
  change_weight: 1.0             # A: unweighted L1/L2
  pixel_clip: null               # A: unclipped
  ghost_weight: null             # A: unweighted (no ghost-change weight)
rp_class_shares: null            # S5: the RP trains on the GDM's prioritised mini-batches
