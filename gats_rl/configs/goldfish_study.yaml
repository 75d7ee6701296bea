# The paper's Goldfish study (section "Hypothesis on negative results", figure fig:goldfish(c)):
# GATS with the true model at depths 0 (DQN), 1, 2, 4, 10 and GATS + Dyna-Q at 1 and 2,
# at the authors' notebook's length and settings (docs/goldfish.md lists each with its source).
# Sources: "paper" = the paper's text; "notebook" = the authors' public notebook (kazizzad/GATS,
# synthetic/Grid.ipynb; ../shared/notes/goldfish-notebook.md).
# The notebook's tree-depth argument also clamps the grid's height (a bug): not copied here.
seed: 0
study:
  # paper's agents + GATS-10 (panel c); shorthands of gats-rl gats keys: gats-2+dyna = {planner.depth: 2, dyna.enabled: true}
  agents: [dqn, gats-1, gats-2, gats-4, gats-10, gats-1+dyna, gats-2+dyna]
  seeds: 5                   # issue: at least 5 seeds per agent
  steps: 2100000             # notebook: 2,100,000 steps per run
  eval_every: 10000          # e_Q and planner error vs Q* (value iteration)
  early_steps: 100000        # the table also reports the episodes of the first 100k steps (the start, by steps)
  smooth: 50                 # (unused by the binned figures; kept for old configs)
  workers: 2                 # processes (1 thread each); agents are split so each step costs about the same
  engine: auto               # auto: compiled where it runs the study (numba, the study's form), else table |
                             # compiled (numba loops: the table engine's draws and episodes, 4-5x faster) |
                             # table | tree (the reference on TrueModelEnv; the table engine's results, ~20x slower)
  dtype: float32             # notebook: float32; float64 rules rounding out (beyond the paper)
  form:                      # the study's form | the authors' notebook's (preset goldfish_study_notebook; docs/goldfish.md)
    loss_reduction: mean     # mean over the batch | sum: the notebook's backward of the clamped TD errors
    replay: aligned          # aligned (true transitions) | notebook: its misaligned states/actions rows (needs buffer.size: all)
    target_init: copy        # copy of Q | independent: its own random init until the first sync (notebook)
    planner_reward: model    # model: the true model's reward | after_move: the imagined cell after the move (notebook)
    planner_terminal_stop: true   # true | false: expand below the bucket and the sharks (notebook)
    planner_y_clamp: grid    # grid | remaining_depth: y clamped to [0, h - 1], h the remaining depth (notebook's bug)
    tie_break: first         # first best in the env's action order (notebook) | random among exact ties
planner:                     # the keys of `gats-rl gats`; each agent sets its own depth or UCT budget (planner.depth,
                             # planner.type, planner.uct.num_simulations / max_depth) and dyna.enabled
  model: exact               # paper: the study gives GATS the true model
  uct:                       # agents 'uct-<simulations>-d<max depth>' (beyond the paper; docs/goldfish.md)
    exploration: puct        # puct (TorchRL PUCTScore, prior softmax(Q / prior_temperature)) | ucb | ucb1
    c: null                  # null: 1.25 for puct, sqrt(2) otherwise
    prior_temperature: 1.0
    backup: max              # max: Xi of the expanded sub-tree | mean: classic UCT
    action_rule: max_value
env:
  name: goldfish
  goldfish:
    width: 10                # paper: 10x10
    height: 10
    start: [0, 0]            # notebook
    bucket: [9, 0]           # notebook
    sharks: null             # notebook: every cell of the row y = 9
    step_cost: 0.05          # paper: "cost of living is 0.05"
    max_steps: 100           # paper; notebook: t < 100
    observation: raw         # notebook: the Q network reads the integer (x, y) as floats, unscaled
    reward_on: arrival       # paper's text; notebook pays on departure (option `departure`, docs/goldfish.md)
    action_order: [up, down, left, right]  # notebook: [up, left, down, right] (which Q output is which move; tie order)
network:
  type: mlp
  num_cells: [50]            # notebook: 2 -> 50 -> 4 on the (x, y) position, PyTorch's default init
optim:
  name: sgd                  # notebook: SGD, lr 1e-4, momentum 0.9
  lr: 0.0001
  momentum: 0.9
loss:
  gamma: 0.99                # paper, notebook
buffer:
  size: all                  # notebook: every transition since the start, never overwritten, sampled uniformly
  batch_size: 64             # notebook
updates:
  update_every: 4            # notebook: one update every 4 steps
  learning_starts: 5000      # notebook: after 5,000 steps
  target_update_steps: 10000 # notebook: target copied every 10,000 env steps (not updates)
exploration:
  eps: 0.1                   # notebook: fixed epsilon 0.1
dyna:
  strategy: leaves           # paper: generated leaf transitions into the replay buffer (notebook has no Dyna-Q)
  num: 4                     # choice (paper silent): per decision and seed
logger:
  progress: true
