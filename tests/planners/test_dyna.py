"""Dyna-Q strategies and DynaQStage: picked transitions match the model, depths and paths are the right ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from gats_rl.planners import tree_search
from gats_rl.planners.dyna import DYNA_STRATEGIES, make_dyna_strategy, transition_keys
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
