"""Dyna-Q strategies and DynaQStage: picked transitions match the model, depths and paths are the right ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from gats_rl.planners import tree_search
from gats_rl.planners.dyna import (
    DYNA_STRATEGIES,
    LeafNodes,
    RandomNodes,
    make_dyna_strategy,
    transition_keys,
)
from tests.helpers import (
    TableModelEnv,
    q_module,
    random_mdp,
)

KEYS = transition_keys(["state"])


def _tree(batch=3, n_actions=3, depth=3, seed=0):
    nxt, rew, term, q = random_mdp(8, n_actions, seed=seed, p_terminal=0.2)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.arange(batch).unsqueeze(-1)}, [batch])
    res = tree_search(root, env, q_module(q), depth=depth, gamma=0.9, return_levels=True)
    return env, q, res


@pytest.mark.parametrize("name, kwargs", [
    ("leaves", {"num": 5}), ("random", {"num": 7}), ("geometric", {"num": 9, "p": 0.5}),
    ("greedy_path", {}), ("eps_greedy_path", {"eps": 0.5}),
])
def test_dyna_strategies_return_transitions_that_match_the_model(name, kwargs):
    env, q, res = _tree()
    g = torch.Generator().manual_seed(0)
    picked = make_dyna_strategy(name, keys=KEYS, generator=g, **kwargs)(res.levels, q_module(q))
    assert set(picked.keys(True, True)) == set(KEYS)
    if "num" in kwargs:
        assert picked.shape == (kwargs["num"],)
    else:
        assert 3 <= picked.shape[0] <= 3 * 3  # one path per root, up to depth steps each
    again = env.step(picked.select("state", "action").clone())
    for key in [("next", "state"), ("next", "reward"), ("next", "done")]:
        assert torch.equal(again[key], picked[key]), key


def test_greedy_path_follows_argmax_q_from_each_root():
    env, q, res = _tree(batch=4, depth=4, seed=1)
    picked = make_dyna_strategy("greedy_path", keys=KEYS)(res.levels, q_module(q))
    s = picked["state"].squeeze(-1)
    assert torch.equal(picked["action"], q[s].argmax(-1))
    # the first 4 rows start at the 4 roots; later rows continue from a previous next state
    assert torch.equal(s[:4], torch.arange(4))
    reachable = set(picked["next", "state"].squeeze(-1)[~picked["next", "done"].squeeze(-1)].tolist())
    assert set(s[4:].tolist()) <= reachable


def test_leaves_and_geometric_pick_the_right_depths():
    env, q, res = _tree(batch=2, depth=3)
    leaves = make_dyna_strategy("leaves", keys=None, num=None)(res.levels, None)
    assert leaves.shape[0] == res.levels[-1].shape[0]
    strat = make_dyna_strategy("geometric", keys=None, num=4000, p=0.5, generator=torch.Generator().manual_seed(0))
    # tag each level's rows with their depth, then compare the drawn depths with P(d) ∝ (1-p)^d
    tagged = [lvl.clone().set("depth", torch.full((lvl.shape[0],), d)) for d, lvl in enumerate(res.levels)]
    counts = torch.bincount(strat(tagged, None)["depth"], minlength=3).double()
    np.testing.assert_allclose((counts / counts.sum()).numpy(), strat.depth_probs(3).numpy(), atol=0.03)


def test_unknown_strategy_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown Dyna-Q strategy 'leafs'.*'leaves'"):
        make_dyna_strategy("leafs")
    assert set(DYNA_STRATEGIES) == {"leaves", "random", "greedy_path", "eps_greedy_path", "geometric"}


def test_pick_draws_num_per_group_uniformly_without_replacement():
    from gats_rl.planners.dyna import pick_per_group

    g = torch.Generator().manual_seed(0)
    group = torch.tensor([0] * 5 + [1] * 2 + [2] * 9 + [3])
    hits = torch.zeros(group.numel())
    for _ in range(3000):
        idx = pick_per_group(group.numel(), 3, g, group)
        assert idx.unique().numel() == idx.numel()  # without replacement
        counts = torch.bincount(group[idx], minlength=4)
        assert counts.tolist() == [3, 2, 3, 1]  # num per group, all of a smaller group
        hits[idx] += 1
    expected = torch.tensor([3 / 5] * 5 + [1.0] * 2 + [3 / 9] * 9 + [1.0])
    torch.testing.assert_close(hits / 3000, expected, atol=0.04, rtol=0)  # uniform within each group
    assert torch.equal(pick_per_group(6, None, g, group[:6]), torch.arange(6))
    assert torch.equal(pick_per_group(6, 10, g), torch.arange(6)) and pick_per_group(6, 4, g).unique().numel() == 4


def test_leaf_and_random_nodes_with_a_group_key_pick_per_group():
    """Grouped by the node's ``state``: min(num, available) transitions of each state."""
    _, _, res = _tree()
    leaves, whole = res.levels[-1], torch.cat(res.levels, 0)
    for strategy, pool in ((LeafNodes(num=2, group_key="state"), leaves), (RandomNodes(num=3, group_key="state"), whole)):
        picked = strategy(res.levels)
        available = torch.bincount(pool["state"].reshape(-1), minlength=8)
        got = torch.bincount(picked["state"].reshape(-1), minlength=8)
        assert torch.equal(got, available.clamp(max=strategy.num)), (got, available)


def test_dyna_stage_stores_into_a_buffer_and_drops_the_tree_when_not_recording():
    from tensordict.nn import TensorDictSequential

    from gats_rl.data.replay import make_replay_buffer
    from gats_rl.planners import TreeSearchPolicy
    from gats_rl.planners.dyna import DynaQStage

    nxt, rew, term, q = random_mdp(6, 3, seed=2)
    planner = TreeSearchPolicy(TableModelEnv(nxt, rew, term), q_module(q), depth=2, gamma=0.9, return_tree=True)
    buffer = make_replay_buffer(100, 4)
    stage = DynaQStage(LeafNodes(num=4), buffer, keys=KEYS)
    policy = TensorDictSequential(planner, stage)
    root = TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6])
    out = policy(root.clone())
    assert len(buffer) == 4 and "search_tree" not in out.keys()
    stage.recording = False
    out = policy(root.clone())
    assert len(buffer) == 4 and "search_tree" not in out.keys()  # dropped, not stored
    assert "search_tree" not in stage(root.clone()).keys()  # no tree: passes through


def _paths(nxt, term, root, length):
    """Every non-terminal action path of ``length`` steps from ``root``: the tree's nodes at that depth."""
    out = [root]
    for _ in range(length):
        out = [int(nxt[s, a]) for s in out for a in range(nxt.shape[1]) if not bool(term[s, a])]
    return out


def test_leaf_nodes_with_per_root_depths_take_each_roots_own_deepest_level():
    """Roots of depths 1, 2 and 3 in one tree: the leaves of root i are the transitions of its
    level depth_i - 1 (A per node of that level), counted against a brute-force enumeration."""
    nxt, rew, term, q = random_mdp(8, 3, seed=5, p_terminal=0.2)
    env = TableModelEnv(nxt, rew, term)
    depth = torch.tensor([1, 2, 3])
    root = TensorDict({"state": torch.tensor([[0], [1], [2]])}, [3])
    res = tree_search(root, env, q_module(q), depth=depth, gamma=0.9, return_levels=True)
    leaves = LeafNodes(keys=[*KEYS, "depth_limit"])(res.levels)
    expected = sum(3 * len(_paths(nxt, term, r, int(d) - 1)) for r, d in zip(range(3), depth))
    assert leaves.shape[0] == expected
    # a leaf transition is one whose child would sit at its root's depth limit
    from collections import Counter

    got = Counter(zip(leaves["state"].squeeze(-1).tolist(), leaves["depth_limit"].tolist()))
    want = Counter()
    for r, d in zip(range(3), depth.tolist()):
        for s in _paths(nxt, term, r, d - 1):
            want[(s, d)] += 3
    assert got == want


def test_greedy_path_infers_the_state_keys_and_reads_extra_ones():
    """Without ``state_keys`` the path strategy finds the node's state keys in the levels
    (all but the tree's own bookkeeping and "next"), including a second key the value
    module reads; passing them explicitly gives the same path."""
    nxt, rew, term, q = random_mdp(8, 3, seed=2)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.arange(4).unsqueeze(-1)}, [4])
    res = tree_search(root, env, q_module(q), depth=3, gamma=0.9, return_levels=True)
    for lvl in res.levels:  # a key carried along with the state, as "member" is in the study
        lvl.set("bias", torch.ones(lvl.shape[0], 1))
    seen = []

    def q_of(s, bias):
        seen.append(bias)
        return q[s.squeeze(-1)] + 0 * bias

    from tensordict.nn import TensorDictModule

    value = TensorDictModule(q_of, in_keys=["state", "bias"], out_keys=["action_value"])
    inferred = make_dyna_strategy("greedy_path", keys=KEYS)(res.levels, value)
    explicit = make_dyna_strategy("greedy_path", keys=KEYS, state_keys=["state", "bias"])(res.levels, value)
    assert seen and torch.equal(inferred["state"], explicit["state"]) and torch.equal(inferred["action"], explicit["action"])
    assert torch.equal(inferred["action"], q[inferred["state"].squeeze(-1)].argmax(-1))


def test_eps_greedy_path_takes_random_actions_at_the_rate_eps_and_stays_a_path():
    nxt, rew, term, q = random_mdp(8, 4, seed=3, p_terminal=0.0)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"state": torch.arange(8).unsqueeze(-1)}, [8])
    res = tree_search(root, env, q_module(q), depth=3, gamma=0.9, return_levels=True)
    g = torch.Generator().manual_seed(0)
    for eps, low, high in ((0.0, 1.0, 1.0), (0.5, 0.55, 0.70), (1.0, 0.17, 0.33)):
        strategy = make_dyna_strategy("eps_greedy_path", eps=eps, keys=KEYS, generator=g)
        greedy = total = 0
        for _ in range(60 if eps else 1):
            picked = strategy(res.levels, q_module(q))
            assert picked.shape[0] == 8 * 3  # no terminals: every path has its 3 steps
            s = picked["state"].squeeze(-1).reshape(3, 8)
            # each step starts where the previous one of its root ended
            assert torch.equal(s[1:], picked["next", "state"].squeeze(-1).reshape(3, 8)[:-1])
            greedy += int((picked["action"] == q[s.reshape(-1)].argmax(-1)).sum())
            total += picked.shape[0]
        # greedy with prob 1 - eps + eps / A
        assert low <= greedy / total <= high, (eps, greedy / total)
