"""UCT by table equals the batched UCT on the model env: the same root values, visit
counts, actions and model calls, compiled (numba) and as plain Python."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from gats_rl.envs import GoldfishLayout, TrueModelEnv
from gats_rl.planners.uct import uct_search
from gats_rl.study import tabular_uct
from gats_rl.study.tabular import EnumeratedModel
from tests.helpers import TableModelEnv, random_mdp

CASES = [(e, b, r) for e in ("puct", "ucb", "ucb1") for b in ("max", "mean") for r in ("max_value", "most_visited")]


@pytest.fixture(params=["compiled", "python"])
def kernel(request, monkeypatch):
    """The numba kernel, or the same code run as plain Python (what runs without numba)."""
    if request.param == "compiled":
        if not tabular_uct.HAS_NUMBA:
            pytest.skip("numba is not installed (pip install -e '.[study]')")
        return tabular_uct.table_uct
    if tabular_uct.HAS_NUMBA:
        for name in ("_search_roots", "_search_root", "_pick"):
            monkeypatch.setattr(tabular_uct, name, getattr(tabular_uct, name).py_func)
    return tabular_uct.table_uct


@pytest.mark.parametrize("exploration, backup, rule", CASES)
def test_table_uct_equals_uct_search_on_random_models(kernel, exploration, backup, rule):
    nxt, rew, term, _ = random_mdp(10, 3, seed=3, p_terminal=0.2)
    env = TableModelEnv(nxt, rew, term)
    states = TensorDict({"state": torch.arange(10).unsqueeze(-1)}, [10])
    model = EnumeratedModel.from_env(env, states, key="state")
    q_table = torch.randn(2, 10, 3, generator=torch.Generator().manual_seed(1))  # two members
    member = torch.tensor([0, 1, 0, 1, 1, 0, 0, 1])
    state = torch.tensor([0, 0, 4, 9, 2, 7, 3, 3])
    sims = torch.tensor([0, 3, 9, 40, 17, 25, 60, 2])
    depth = torch.tensor([3, 2, 5, 8, 1, 4, 12, 2])
    values, visits, action, calls = kernel(model, q_table, member, state, sims, depth, 0.9, exploration=exploration,
                                           c=1.1, prior_temperature=0.5, backup=backup, action_rule=rule)
    for m in (0, 1):  # the model env carries no member key: one search per member's roots
        mine = member == m
        q = TensorDictModule(lambda s, m=m: q_table[m, s.squeeze(-1)], in_keys=["state"], out_keys=["action_value"])
        ref = uct_search(TensorDict({"state": state[mine].unsqueeze(-1)}, [int(mine.sum())]), env, q,
                         num_simulations=sims[mine], max_depth=depth[mine], gamma=0.9, exploration=exploration, c=1.1,
                         prior_temperature=0.5, backup=backup, action_rule=rule)
        torch.testing.assert_close(values[mine], ref.values, rtol=0, atol=0)
        assert torch.equal(visits[mine], ref.visits) and torch.equal(action[mine], ref.action)
        assert torch.equal(calls[mine], ref.model_calls)


def test_table_uct_equals_uct_search_on_goldfish(kernel):
    """The study's case: the Goldfish true model, an MLP Q per member, budgets of GATS-2
    and GATS-4 (20 and 340 calls) at depths 10 and 50."""
    layout = GoldfishLayout()
    env = TrueModelEnv.from_goldfish(layout)
    cells = layout.all_cells()
    obs = cells.float() / 9
    model = EnumeratedModel.from_env(env, TensorDict({"observation": obs, "position": cells}, [cells.shape[0]]))
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))
    with torch.no_grad():
        q_table = net(obs).unsqueeze(0)
    rows = torch.tensor([0, 5, 37, 61, 0, 88])
    sims, depth = torch.tensor([20, 20, 340, 340, 340, 20]), torch.tensor([10, 50, 10, 50, 50, 10])
    values, visits, action, calls = kernel(model, q_table, torch.zeros(6, dtype=torch.long), rows, sims, depth, 0.99)
    q_lookup = TensorDictModule(lambda p: q_table[0, model.index_of(p)], in_keys=["position"],
                                out_keys=["action_value"])
    root = TensorDict({"observation": obs[rows], "position": cells[rows]}, [6])
    ref = uct_search(root, env, q_lookup, num_simulations=sims, max_depth=depth, gamma=0.99)
    torch.testing.assert_close(values, ref.values, rtol=0, atol=0)
    assert torch.equal(visits, ref.visits) and torch.equal(action, ref.action) and torch.equal(calls, ref.model_calls)


def test_bad_settings_name_what_is_allowed():
    nxt, rew, term, q = random_mdp(4, 2, seed=0)
    model = EnumeratedModel.from_env(TableModelEnv(nxt, rew, term),
                                     TensorDict({"state": torch.arange(4).unsqueeze(-1)}, [4]), key="state")
    args = (model, q.unsqueeze(0), torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long), 4, 2, 0.9)
    with pytest.raises(ValueError, match=r"unknown UCT exploration 'x'; choose one of \['puct', 'ucb', 'ucb1'\]"):
        tabular_uct.table_uct(*args, exploration="x")
    with pytest.raises(ValueError, match="unknown UCT backup 'x'"):
        tabular_uct.table_uct(*args, backup="x")


@pytest.mark.parametrize("exploration, backup", [("puct", "max"), ("ucb1", "max"), ("ucb", "mean"), ("ucb1", "mean")])
def test_table_uct_breaks_ties_as_uct_search_does(kernel, exploration, backup):
    """A zero Q table and rewards in {-1, 0, 1}: scores tie everywhere, so both tie rules
    (the higher value, then the lower action) decide the search."""
    g = torch.Generator().manual_seed(5)
    nxt = torch.randint(6, (6, 3), generator=g)
    rew = torch.randint(-1, 2, (6, 3), generator=g).float()
    term = torch.rand(6, 3, generator=g) < 0.2
    env = TableModelEnv(nxt, rew, term)
    model = EnumeratedModel.from_env(env, TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6]), key="state")
    q_table = torch.zeros(1, 6, 3)
    state, sims, depth = torch.arange(6), torch.tensor([5, 9, 14, 3, 30, 7]), torch.tensor([3, 2, 4, 6, 5, 3])
    values, visits, action, calls = kernel(model, q_table, torch.zeros(6, dtype=torch.long), state, sims, depth, 0.9,
                                           exploration=exploration, backup=backup)
    q = TensorDictModule(lambda s: q_table[0, s.squeeze(-1)], in_keys=["state"], out_keys=["action_value"])
    ref = uct_search(TensorDict({"state": state.unsqueeze(-1)}, [6]), env, q, num_simulations=sims, max_depth=depth,
                     gamma=0.9, exploration=exploration, backup=backup)
    assert torch.equal(values, ref.values) and torch.equal(visits, ref.visits)
    assert torch.equal(action, ref.action) and torch.equal(calls, ref.model_calls)


def test_table_uct_checks_what_the_compiled_loops_would_index():
    nxt, rew, term, q = random_mdp(4, 2, seed=0)
    model = EnumeratedModel.from_env(TableModelEnv(nxt, rew, term),
                                     TensorDict({"state": torch.arange(4).unsqueeze(-1)}, [4]), key="state")
    one = torch.zeros(1, dtype=torch.long)
    run = tabular_uct.table_uct
    with pytest.raises(ValueError, match=r"members must be in \[0, 1\), got 7..7"):
        run(model, q.unsqueeze(0), torch.tensor([7]), one, 4, 2, 0.9)
    with pytest.raises(ValueError, match="got 2 members but 1 states"):
        run(model, q.unsqueeze(0), torch.zeros(2, dtype=torch.long), one, 4, 2, 0.9)
    with pytest.raises(ValueError, match=r"states must be rows of the model, in \[0, 4\)"):
        run(model, q.unsqueeze(0), one, torch.tensor([4]), 4, 2, 0.9)
    with pytest.raises(ValueError, match=r"q_table must be \[members, 4, 2\]"):
        run(model, q, one, one, 4, 2, 0.9)
    with pytest.raises(ValueError, match="must be >= 0"):
        run(model, q.unsqueeze(0), one, one, -1, 2, 0.9)
    with pytest.raises(ValueError, match="prior_temperature must be > 0"):
        run(model, q.unsqueeze(0), one, one, 4, 2, 0.9, prior_temperature=0.0)
