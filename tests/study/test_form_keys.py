"""Each ``study.form`` key (and ``env.goldfish.action_order``) changes what it claims and
nothing else: the planner's forms against a brute-force recursion, the loss's reduction,
the target's initialisation, the notebook's replay bookkeeping, the tie-break, the action
order, and whole runs in which a key must not matter."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch import nn

from gats_rl.config import load_config
from gats_rl.envs import GoldfishLayout
from gats_rl.envs.goldfish import MOVES, NOTEBOOK_ACTION_ORDER
from gats_rl.study import engines
from gats_rl.study.agents import parse_agents
from gats_rl.study.ensemble import StackedEnsemble
from gats_rl.study.ensemble_dqn import EnsembleDQN
from gats_rl.study.replay import NotebookReplay
from gats_rl.study.tabular import LevelTables, PlannerForm, form_search, random_among_ties

GAMMA = 0.99


def _brute_force(layout: GoldfishLayout, form: PlannerForm, q: torch.Tensor, x: int, y: int, h: int) -> list[float]:
    """Xi of the depth-h tree from (x, y), by plain recursion over imagined cells (float64)."""
    grid = layout.terminal_grid()

    def value(x, y, h):
        if h == 0:
            return max(q[x * layout.height + y].tolist())
        return max(xi(x, y, h))

    def xi(x, y, h):
        out = []
        for a, name in enumerate(layout.action_order):
            dx, dy = MOVES[name]
            y_top = h - 1 if form.y_clamp == "remaining_depth" else layout.height - 1
            nx = min(max(x + dx, 0), layout.width - 1)
            ny = min(max(y + dy, 0), y_top) if dy else y
            if form.reward == "after_move":
                code = int(grid[nx, ny])
                reward = {1: layout.bucket_reward, -1: layout.shark_reward, 0: 0.0}[code] - layout.step_cost
                stop = code != 0
            else:
                true_next, r, t = layout.transition(torch.tensor([x, y]), torch.tensor(a))
                reward, stop = float(r), bool(t)
                if form.y_clamp == "grid":
                    nx, ny = true_next.tolist()
            below = 0.0 if (stop and form.terminal_stop) else value(nx, ny, h - 1)
            out.append(reward + GAMMA * below)
        return out

    return xi(x, y, h) if h else q[x * layout.height + y].tolist()


@pytest.mark.parametrize("reward_on", ["arrival", "departure"])
@pytest.mark.parametrize("order", ["default", "notebook"])
def test_every_planner_form_matches_a_brute_force_recursion(reward_on, order):
    kwargs = {} if order == "default" else {"action_order": NOTEBOOK_ACTION_ORDER}
    layout = GoldfishLayout(width=5, height=4, bucket=(4, 0), reward_on=reward_on, **kwargs)
    torch.manual_seed(0)
    q = torch.randn(layout.num_states, 4, dtype=torch.float64) * 3
    for reward, stop, clamp in itertools.product(["model", "after_move"], [True, False], ["grid", "remaining_depth"]):
        form = PlannerForm(reward, stop, clamp)
        tables = LevelTables.from_layout(layout, form, 4)
        for depth in range(0, 5):
            xi = form_search(tables, q.unsqueeze(0), torch.tensor([depth]), GAMMA)[0]
            for row, (x, y) in enumerate(layout.all_cells().tolist()):
                want = torch.tensor(_brute_force(layout, form, q, x, y, depth), dtype=torch.float64)
                assert torch.allclose(xi[row], want, atol=1e-9), (form, depth, (x, y), xi[row], want)


def test_the_model_form_is_table_search_and_the_notebook_clamp_refuses_depths_beyond_the_grid():
    from gats_rl.envs import GoldfishEnv, TrueModelEnv
    from gats_rl.study.tabular import EnumeratedModel, table_search

    layout = GoldfishLayout()
    cells = layout.all_cells()
    env = GoldfishEnv(layout)
    from tensordict import TensorDict
    model = EnumeratedModel.from_env(TrueModelEnv.from_goldfish(env), TensorDict(
        {"observation": env.observation_from_position(cells), "position": cells}, [cells.shape[0]]))
    q = torch.randn(3, layout.num_states, 4)
    depth = torch.tensor([0, 2, 5])
    tables = LevelTables.from_layout(layout, PlannerForm(), 5)
    assert torch.equal(form_search(tables, q, depth, GAMMA), table_search(model, q, depth, GAMMA))
    with pytest.raises(ValueError, match="leaves the 10x10 grid.*depth 11"):
        LevelTables.from_layout(layout, PlannerForm.notebook(), 11)


def _same(a, b) -> bool:
    """Two parameter TensorDicts hold equal tensors under the same keys."""
    keys = sorted(a.keys(True, True))
    return keys == sorted(b.keys(True, True)) and all(torch.equal(a.get(k), b.get(k)) for k in keys)


def _mlp():
    return nn.Sequential(nn.Linear(2, 50), nn.ReLU(), nn.Linear(50, 4))


def _batch(K=3, B=64):
    g = torch.Generator().manual_seed(1)
    obs = torch.randint(0, 10, (K, B, 2), generator=g).float()
    nxt = torch.randint(0, 10, (K, B, 2), generator=g).float()
    return obs, torch.randint(0, 4, (K, B), generator=g), nxt, torch.randn(K, B, generator=g), \
        torch.rand(K, B, generator=g) < 0.2


def test_the_summed_loss_takes_a_step_batch_times_the_mean_and_changes_nothing_else():
    steps = {}
    for reduction in ("mean", "sum"):
        ens = StackedEnsemble(_mlp, [0, 1, 2])
        before = ens.params.detach().clone()
        dqn = EnsembleDQN(ens, gamma=GAMMA, lr=1e-4, momentum=0.9, reduction=reduction)
        loss = dqn.update_from(*_batch())
        # The first SGD step (momentum buffer = gradient) moves each parameter by -lr * grad.
        grads = [p.grad.clone() for p in ens.parameters()]
        moved = [(a - b).abs().max() for a, b in zip(ens.params.detach().values(True, True), before.values(True, True))]
        steps[reduction] = (grads, loss, moved)
    for mean_grad, sum_grad in zip(steps["mean"][0], steps["sum"][0]):
        assert torch.allclose(sum_grad, 64 * mean_grad, rtol=1e-5, atol=1e-7)
        assert mean_grad.abs().max() > 0
    assert torch.allclose(steps["sum"][1], 64 * steps["mean"][1], rtol=1e-5)
    assert all(m_sum > 30 * m_mean for m_sum, m_mean in zip(steps["sum"][2], steps["mean"][2]))
    with pytest.raises(ValueError, match="reduction must be 'mean' or 'sum', got 'max'"):
        EnsembleDQN(StackedEnsemble(_mlp, [0]), gamma=GAMMA, lr=1e-4, momentum=0.9, reduction="max")


def _setup(overrides):
    cfg = load_config("goldfish_study", overrides=["study.steps=10", *overrides])
    return engines._Setup(parse_agents(["dqn", "gats-2"]), cfg, [4, 5])


def test_an_independent_target_is_the_notebooks_second_net_and_leaves_q_unchanged():
    copy, indep = _setup([]), _setup(["study.form.target_init=independent"])
    assert _same(copy.ensemble.params.detach(), indep.ensemble.params.detach())
    assert _same(copy.learner.target, copy.ensemble.params.detach())
    for m, seed in enumerate(indep.member_seeds):  # Q, then Target_Q, from torch.manual_seed(seed)
        torch.manual_seed(seed)
        _mlp()
        second = _mlp()
        assert torch.equal(indep.learner.target[m]["2", "weight"], second[2].weight.detach())
        assert not torch.equal(indep.learner.target[m]["2", "weight"], indep.ensemble.params[m]["2", "weight"])
    indep.learner.sync_target()
    assert _same(indep.learner.target, indep.ensemble.params.detach())


def test_the_notebook_replay_reads_the_notebooks_misaligned_rows():
    """Against the notebook's own bookkeeping in plain lists, over episodes of random play."""
    K, S, A, start, steps = 2, 12, 4, 0, 200
    g = torch.Generator().manual_seed(0)
    reward_flat, term_flat = torch.arange(S * A).float(), torch.arange(S * A) % 3 == 0
    replay = NotebookReplay(steps, S, A, start, g, num_members=K,
                            tables=(torch.zeros(S * A, dtype=torch.long), reward_flat, term_flat))
    states = [[start] for _ in range(K)]
    acts, rows = [[] for _ in range(K)], [[] for _ in range(K)]
    pos = torch.zeros(K, dtype=torch.long)
    for _ in range(steps):
        a = torch.randint(0, A, (K,), generator=g)
        nxt = torch.randint(0, S, (K,), generator=g)
        over = torch.rand(K, generator=g) < 0.1
        replay.add_steps(pos, a, nxt, over)
        for k in range(K):
            acts[k].append(int(a[k]))
            rows[k].append(int(pos[k]) * A + int(a[k]))
            states[k].append(int(nxt[k]))
            if over[k]:
                states[k].append(start)
        pos = torch.where(over, start, nxt)
    g.manual_seed(7)
    s, a, s2, r, t = replay.sample(32)
    g.manual_seed(7)
    j = (torch.rand(K, 32, generator=g) * steps).long()
    for k in range(K):
        assert s[k].tolist() == [states[k][i] for i in j[k].tolist()]
        assert s2[k].tolist() == [states[k][i + 1] for i in j[k].tolist()]
        assert a[k].tolist() == [acts[k][i] for i in j[k].tolist()]
        assert r[k].tolist() == [float(rows[k][i]) for i in j[k].tolist()]
        assert t[k].tolist() == [rows[k][i] % 3 == 0 for i in j[k].tolist()]
    # The misalignment is real: after the first episode, (s, a) is not the stored true pair.
    true_state = [[rows[k][i] // A for i in j[k].tolist()] for k in range(K)]
    assert any(s[k].tolist() != true_state[k] for k in range(K))


def test_the_notebook_replay_written_in_blocks_holds_what_step_by_step_writes_hold():
    K, S, A, start, steps = 3, 12, 4, 5, 300
    g = torch.Generator().manual_seed(1)
    tables = (torch.zeros(S * A, dtype=torch.long), torch.zeros(S * A), torch.zeros(S * A, dtype=torch.bool))
    each, blocks = (NotebookReplay(steps, S, A, start, torch.Generator(), num_members=K, tables=tables) for _ in range(2))
    done = 0
    for T in (1, 7, 64, 3, 100, 125):  # blocks of several lengths, 300 steps in all
        s, a = torch.randint(0, S, (K, T), generator=g), torch.randint(0, A, (K, T), generator=g)
        nxt, over = torch.randint(0, S, (K, T), generator=g), torch.rand(K, T, generator=g) < 0.2
        for t in range(T):
            each.add_steps(s[:, t], a[:, t], nxt[:, t], over[:, t])
        blocks.add_step_blocks(s, a, nxt, over)
        done += T
    assert done == steps and int(over.sum()) > 0
    for name in ("flat", "states", "size", "num_rows"):
        assert torch.equal(getattr(blocks, name), getattr(each, name)), name
    assert int(each.num_rows.min()) > steps + 10  # start rows were appended


def test_random_ties_draw_uniformly_among_exact_ties_only():
    values = torch.tensor([[1.0, 3.0, 3.0, 0.0], [5.0, 1.0, 2.0, 3.0], [2.0, 2.0, 2.0, 2.0]])
    g = torch.Generator().manual_seed(0)
    picks = torch.stack([random_among_ties(values, g) for _ in range(4000)])
    assert set(picks[:, 0].tolist()) == {1, 2} and abs((picks[:, 0] == 1).float().mean() - 0.5) < 0.04
    assert set(picks[:, 1].tolist()) == {0}
    counts = torch.bincount(picks[:, 2], minlength=4).float() / 4000
    assert (counts - 0.25).abs().max() < 0.03


def test_the_notebook_action_order_renames_the_moves_and_nothing_else():
    base, nb = GoldfishLayout(), GoldfishLayout(action_order=NOTEBOOK_ACTION_ORDER)
    perm = [base.action_order.index(name) for name in nb.action_order]  # notebook index -> default index
    cells = base.all_cells()
    for a in range(4):
        want = base.transition(cells, torch.full((cells.shape[0],), perm[a]))
        got = nb.transition(cells, torch.full((cells.shape[0],), a))
        assert all(torch.equal(x, y) for x, y in zip(want, got))
    assert torch.equal(nb.q_star(), base.q_star()[..., perm])
    assert nb.best_and_worst_return() == base.best_and_worst_return()
    with pytest.raises(ValueError, match="permutation of.*got \\['up', 'up', 'down', 'right'\\]"):
        GoldfishLayout(action_order=("up", "up", "down", "right"))


def _run(agents, overrides, steps=6000):
    # (the table engine for every form: `auto` would run the study's own form compiled, whose
    # weights differ from the table engine's in the last bits)
    cfg = load_config("goldfish_study", overrides=[f"study.steps={steps}", "study.eval_every=3000",
                                                   "updates.learning_starts=2000", "study.engine=table", *overrides])
    return engines.run_agents(parse_agents(agents), cfg, [0, 1], progress=False)


@pytest.mark.parametrize("key", ["planner_reward=after_move", "planner_terminal_stop=false",
                                 "planner_y_clamp=remaining_depth"])
def test_planner_keys_leave_dqn_unchanged_and_change_gats(key):
    # (In the notebook's env, which pays on departure, so that an after-move reward differs
    # from the model's on every terminal cell, not by the life cost alone.)
    env = ["env.goldfish.reward_on=departure"]
    base, changed = _run(["dqn", "gats-2"], env), _run(["dqn", "gats-2"], [*env, f"study.form.{key}"])
    assert base[0]["episodes"] == changed[0]["episodes"]
    assert _same(base[0]["params"], changed[0]["params"])
    assert base[0]["errors"] == changed[0]["errors"]  # DQN's e_Q and planner error (its Q)
    assert base[1]["episodes"] != changed[1]["episodes"]


@pytest.mark.parametrize("key", ["loss_reduction=sum", "target_init=independent", "replay=notebook"])
def test_learner_keys_change_nothing_before_the_first_update(key):
    base, changed = _run(["gats-1"], [])[0], _run(["gats-1"], [f"study.form.{key}"])[0]
    before = [[e for e in seed if e[0] <= 2000] for seed in base["episodes"]]
    assert before == [[e for e in seed if e[0] <= 2000] for seed in changed["episodes"]]
    assert before[0]  # there were episodes to compare
    assert not _same(base["params"], changed["params"])


def test_random_ties_run_in_the_table_engine_and_change_the_tied_choices():
    # At depth 1 the notebook's clamp sends both "up" and "down" to row 0: exact ties everywhere.
    form = ["study.form.planner_y_clamp=remaining_depth"]
    first = _run(["gats-1"], form, steps=3000)[0]
    drawn = _run(["gats-1"], [*form, "study.form.tie_break=random"], steps=3000)[0]
    assert first["episodes"] != drawn["episodes"]
    assert len(drawn["episodes"][0]) > 0


def test_the_tree_engine_refuses_the_notebook_form():
    cfg = load_config("goldfish_study", overrides=["study.steps=10", "study.engine=tree",
                                                   "study.form.tie_break=random"])
    with pytest.raises(ValueError, match=r"study.form \['tie_break'\].*study.engine: table only"):
        engines.run_agents(parse_agents(["dqn"]), cfg, [0], progress=False)
    cfg = load_config("goldfish_study", overrides=["study.steps=10", "buffer.size=1000", "study.form.replay=notebook"])
    with pytest.raises(ValueError, match="needs buffer.size: all, got 1000"):
        engines.run_agents(parse_agents(["dqn"]), cfg, [0], progress=False)


def test_an_initial_q_offset_shifts_every_members_initial_q_and_its_target_and_nothing_else():
    plain, shifted = _setup([]), _setup(["study.init_q_offset=-2.5"])
    obs = torch.tensor([[x, y] for x in range(10) for y in range(10)], dtype=torch.float32)
    q0, q1 = plain.ensemble.all_members(obs), shifted.ensemble.all_members(obs)
    assert torch.allclose(q1, q0 - 2.5, atol=1e-5) and not torch.allclose(q1, q0)
    for key, value in plain.ensemble.params.detach().items(True, True):
        other = shifted.ensemble.params.detach()[key]
        if key == ("2", "bias"):
            assert torch.allclose(other, value - 2.5)
        else:
            assert torch.equal(other, value)
    assert _same(shifted.learner.target, shifted.ensemble.params.detach())
    # The notebook's independent target is shifted too: both nets are "the initial Q".
    indep = _setup(["study.form.target_init=independent", "study.init_q_offset=1.0"])
    indep0 = _setup(["study.form.target_init=independent"])
    assert torch.allclose(indep.learner.target["2", "bias"], indep0.learner.target["2", "bias"] + 1.0)
    with pytest.raises(ValueError, match="init_q_offset"):
        load_config("goldfish_study", overrides=["study.init_q_offset=high"])


def test_the_study_honours_double_dqn_and_refuses_learner_keys_it_has_one_form_of():
    assert _setup(["loss.double_dqn=true"]).learner.double and not _setup([]).learner.double
    agents = parse_agents(["dqn", "gats-2"])
    for override, match in (("loss.loss_function=l2", "loss.loss_function: .*only 'smooth_l1'.*got 'l2'"),
                            ("updates.target_update=soft", "updates.target_update: .*only 'hard'.*got 'soft'"),
                            ("updates.max_grad_norm=10", "updates.max_grad_norm: .*only None.*got 10"),
                            ("network.activation=tanh", "network.activation: .*only 'relu'.*got 'tanh'")):
        cfg = load_config("goldfish_study", overrides=[override])
        with pytest.raises(ValueError, match=match):
            engines.check_study(agents, cfg)
