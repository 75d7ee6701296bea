# The Goldfish study in the authors' notebook's exact form: every `study.form` key and the
# env's reward timing and action order set to what kazizzad/GATS `synthetic/Grid.ipynb`
# does (lookahead 0; Grid-Copy1/2.ipynb are the same with lookahead 1 and 2), read in
# ../shared/notes/goldfish-notebook.md. Same agents, seeds and length as `goldfish_study`.
# tests/study/test_notebook_form.py checks this form against a plain transcription of the
# notebook's loop and `recurs`. docs/goldfish.md, "The notebook's form", lists each key.
defaults: [goldfish_study]
env:
  goldfish:
    reward_on: departure                 # notebook: the reward of the state *before* the move, life cost on the last step too
    action_order: [up, left, down, right] # notebook: 0 y-1, 1 x-1, 2 y+1, 3 x+1
updates:
  learning_starts: 5001                  # notebook: `if time > 5000` (and `time % 4 == 0`): the first update at step 5004
study:
  form:
    loss_reduction: sum                  # notebook: `current_value.backward(d_error.data)`: the clamped TD errors summed over the batch of 64
    replay: notebook                     # notebook: `states` gets an extra start row per episode after the first; (states[j], actions[j], rewards[j], states[j+1]) misaligned
    target_init: independent             # notebook: `Target_Q = DQN(...)`, its own random init until the first copy at step 10,000
    planner_reward: after_move           # notebook `recurs`: the reward of the imagined state after the move
    planner_terminal_stop: false         # notebook `recurs`: expands below the bucket and the sharks
    planner_y_clamp: remaining_depth     # notebook `recurs`: `clamp(y +- 1, 0, h - 1)` with h the remaining depth (a bug)
    tie_break: first                     # notebook `recurs`: strict `>`: the first best in the action order
