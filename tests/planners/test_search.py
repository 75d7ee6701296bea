"""tree_search: Xi against brute-force enumeration, batching, pruning, budgets, transpositions, per-root depths."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from gats_rl.envs import GoldfishLayout, TrueModelEnv
from gats_rl.planners import TreeSearchPolicy, tree_search, tree_size
from tests.helpers import (
    TableModelEnv,
    brute_force_xi,
    q_module,
    random_mdp,
)


@pytest.mark.parametrize("batch, n_actions, depth", [(1, 2, 1), (3, 3, 2), (4, 2, 4), (2, 4, 3), (5, 3, 0)])
@pytest.mark.parametrize("one_hot", [False, True])
def test_xi_equals_brute_force_enumeration(batch, n_actions, depth, one_hot):
    n_states, gamma = 7, 0.9
    nxt, rew, term, q = random_mdp(n_states, n_actions, seed=batch * 100 + depth)
    env = TableModelEnv(nxt, rew, term, one_hot=one_hot)
    roots = torch.randint(n_states, (batch, 1), generator=torch.Generator().manual_seed(depth))
    root = TensorDict({"state": roots}, [batch])
    res = tree_search(root, env, q_module(q), depth=depth, gamma=gamma)
    expected = torch.stack([brute_force_xi(int(s), nxt, rew, term, q, depth, gamma) for s in roots.squeeze(-1)])
    torch.testing.assert_close(res.values, expected, atol=1e-5, rtol=1e-5)
    assert torch.equal(res.action, expected.argmax(-1))
    assert term.any()  # the trees do contain terminals
    # the transposition merge gives the same values on the same tree
    merged = tree_search(root, env, q_module(q), depth=depth, gamma=gamma, transposition_key="state")
    torch.testing.assert_close(merged.values, res.values, atol=1e-5, rtol=1e-5)
    for m, plain in zip(merged.nodes_per_level[1:], res.nodes_per_level[1:]):
        assert m <= min(plain, n_states * n_actions)


def test_batch_of_roots_equals_each_root_alone():
    nxt, rew, term, q = random_mdp(9, 3, seed=3)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.arange(9).unsqueeze(-1)}, [9])
    together = tree_search(root, env, q_module(q), depth=3, gamma=0.95).values
    alone = torch.cat([tree_search(root[i : i + 1], env, q_module(q), depth=3, gamma=0.95).values for i in range(9)])
    torch.testing.assert_close(together, alone)
    chunked = tree_search(root, env, q_module(q), depth=3, gamma=0.95, chunk_size=5).values
    torch.testing.assert_close(together, chunked)


def test_each_level_is_one_batched_model_call_and_terminals_are_pruned():
    nxt, rew, term, q = random_mdp(6, 3, seed=4, p_terminal=0.0)
    env = TableModelEnv(nxt, rew, term)
    calls = []
    orig = env._step
    env._step = lambda td: (calls.append(td.shape[0]), orig(td))[1]
    root = TensorDict({"state": torch.zeros(4, 1, dtype=torch.int64)}, [4])
    res = tree_search(root, env, q_module(q), depth=3, gamma=0.9)
    assert calls == [4 * 3, 4 * 9, 4 * 27] == res.nodes_per_level
    assert sum(calls) == tree_size(4, 3, 3)
    # all transitions terminal: nothing is expanded below the first level
    env2 = TableModelEnv(nxt, rew, torch.ones_like(term))
    res2 = tree_search(root, env2, q_module(q), depth=3, gamma=0.9)
    assert res2.nodes_per_level == [12, 0, 0]
    torch.testing.assert_close(res2.values, rew[0].expand(4, 3))


def test_node_budget_error_names_depth_actions_and_bytes():
    nxt, rew, term, q = random_mdp(5, 6, seed=6)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.zeros(8, 1, dtype=torch.int64)}, [8])
    with pytest.raises(MemoryError, match=r"depth-9 tree over 6 actions for 8 roots has 80,621,568 leaves: 0.60 GiB"):
        tree_search(root, env, q_module(q), depth=9, gamma=0.9, max_tree_bytes=2**28)


def test_goldfish_deep_tree_with_transpositions_finds_the_optimal_path():
    """Depth 10 over 4 actions (about 10^6 leaves as a plain tree) from the start with Q = 0:
    the merged tree sees the bucket 9 steps right and values it exactly."""
    layout = GoldfishLayout()
    env = TrueModelEnv.from_goldfish(layout)
    zero_q = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 4), in_keys=["observation"], out_keys=["action_value"])
    policy = TreeSearchPolicy(env, zero_q, depth=10, gamma=0.99, transposition_key="position", max_tree_bytes=2**20)
    root = env.reset().unsqueeze(0)
    policy(root)
    expected_right = sum(-0.05 * 0.99**h for h in range(8)) + 0.99**8 * 1.0
    assert int(root["action"]) == 3  # right
    assert float(root["plan_value"][0, 3]) == pytest.approx(expected_right, abs=1e-5)
    # q* from value iteration: depth-10 planning with Q = 0 is exact here (the bucket is 9 steps away)
    q_star = layout.q_star(0.99)
    assert float(root["plan_value"][0, 3]) == pytest.approx(float(q_star[0, 0, 3]), abs=1e-5)
    # docs/planner.md: merged, each level steps at most 90 live cells x 4 actions, <= 100 nodes
    res = tree_search(env.reset().unsqueeze(0), env, zero_q, depth=10, gamma=0.99, transposition_key="position")
    nodes = [n // 4 for n in res.nodes_per_level]  # nodes expanded per level (4 transitions each)
    assert len(nodes) == 10 and max(nodes) <= 100  # cells within d moves of the corner: 1, 3, 6, 10, ...
    assert nodes[:4] == [1, 3, 6, 10]
    with pytest.raises(MemoryError):
        TreeSearchPolicy(env, zero_q, depth=10, gamma=0.99, max_tree_bytes=2**20)(env.reset().unsqueeze(0))


@pytest.mark.parametrize("merge", [None, "state"])
def test_per_root_depths_equal_separate_searches(merge):
    nxt, rew, term, q = random_mdp(8, 3, seed=21)
    env = TableModelEnv(nxt, rew, term)
    depths = torch.tensor([0, 3, 1, 2, 3, 0])
    root = TensorDict({"state": torch.tensor([[1], [2], [3], [4], [2], [5]])}, [6])
    mixed = tree_search(root, env, q_module(q), depth=depths, gamma=0.9, transposition_key=merge, return_levels=True)
    for i, d in enumerate(depths.tolist()):
        alone = tree_search(root[i : i + 1], env, q_module(q), depth=d, gamma=0.9)
        torch.testing.assert_close(mixed.values[i : i + 1], alone.values, atol=1e-5, rtol=1e-5)
        expected = brute_force_xi(int(root["state"][i]), nxt, rew, term, q, d, 0.9)
        torch.testing.assert_close(mixed.values[i], expected, atol=1e-5, rtol=1e-5)
    # levels record each transition's root depth; the first level holds only the roots of depth >= 1
    assert mixed.levels[0].shape[0] == 3 * 4 and set(mixed.levels[0]["depth_limit"].tolist()) == {1, 2, 3}


def test_node_budget_counts_bytes_per_node_and_per_root_depths_exactly():
    """The guard's arithmetic: Goldfish nodes hold 24 bytes (float32[2] + int64[2]); a
    tree of exactly the budget runs, one byte less raises, with one depth or one per root."""
    env = TrueModelEnv.from_goldfish(GoldfishLayout())
    zero_q = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 4), in_keys=["observation"], out_keys=["action_value"])
    root = env.reset(TensorDict({}, [2])).select("observation", "position")
    for depth, leaves in ((3, 2 * 4**3), (torch.tensor([1, 3]), 4 + 4**3)):
        tree_search(root, env, zero_q, depth=depth, gamma=0.9, max_tree_bytes=24 * leaves)
        with pytest.raises(MemoryError, match=f"has {leaves:,} leaves"):
            tree_search(root, env, zero_q, depth=depth, gamma=0.9, max_tree_bytes=24 * leaves - 1)


def test_returned_levels_hold_each_childs_backed_up_value():
    """``node_value`` of a returned transition: 0 when it terminates, else the value of the
    node it reaches (max Q at the deepest level, max of the backed-up bracket above)."""
    nxt, rew, term, q = random_mdp(7, 3, seed=4, p_terminal=0.3)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.arange(7).unsqueeze(-1)}, [7])
    res = tree_search(root, env, q_module(q), depth=2, gamma=0.9, return_levels=True)
    v1 = torch.where(term, 0.0, q.max(-1).values[nxt])  # value of each (state, action)'s child at the last level
    bracket = rew + 0.9 * v1  # [state, action] at depth 1
    for d, lvl in enumerate(res.levels):
        s = lvl["state"].squeeze(-1)
        a, s2 = lvl["action"], lvl["next", "state"].squeeze(-1)
        value_of_child = q[s2].max(-1).values if d == 1 else bracket[s2].max(-1).values
        expected = torch.where(term[s, a], 0.0, value_of_child)
        torch.testing.assert_close(lvl["node_value"], expected)


def test_merging_on_a_float_key_takes_the_general_path_and_equals_the_integer_merge():
    """Float keys cannot be folded into one integer: they go through ``torch.unique(dim=0)``
    and merge exactly the same nodes as the integer position."""
    env = TrueModelEnv.from_goldfish(GoldfishLayout())
    q = torch.randn(10, 10, 4, generator=torch.Generator().manual_seed(0))
    q_mod = TensorDictModule(lambda p: q[p[..., 0], p[..., 1]], in_keys=["position"], out_keys=["action_value"])
    root = env.reset(TensorDict({}, [3])).select("observation", "position")
    root["position"] = torch.tensor([[0, 0], [4, 2], [9, 8]])
    root["observation"] = root["position"].float() / 9
    by_int = tree_search(root, env, q_mod, depth=4, gamma=0.9, transposition_key="position")
    by_float = tree_search(root, env, q_mod, depth=4, gamma=0.9, transposition_key="observation")
    plain = tree_search(root, env, q_mod, depth=4, gamma=0.9)
    torch.testing.assert_close(by_float.values, plain.values)
    torch.testing.assert_close(by_int.values, plain.values)
    assert by_float.nodes_per_level == by_int.nodes_per_level < plain.nodes_per_level
