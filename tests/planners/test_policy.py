"""TreeSearchPolicy: the keys it reads and writes, set_keys, and its construction-time spec checks."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from gats_rl.envs import GoldfishEnv
from gats_rl.planners import TreeSearchPolicy, tree_search
from tests.helpers import (
    TableModelEnv,
    q_module,
    random_mdp,
)


def test_depth_zero_is_greedy_q_and_policy_writes_its_keys():
    nxt, rew, term, q = random_mdp(5, 4, seed=5)
    env = TableModelEnv(nxt, rew, term, one_hot=True)
    policy = TreeSearchPolicy(env, q_module(q), depth=0, gamma=0.9)
    td = TensorDict({"state": torch.arange(5).unsqueeze(-1)}, [5])
    out = policy(td)
    assert torch.equal(out["action"].long().argmax(-1), q.argmax(-1))
    assert out["action"].shape == (5, 4)
    torch.testing.assert_close(out["plan_value"], q)
    torch.testing.assert_close(out["chosen_plan_value"], q.max(-1, keepdim=True).values)
    single = policy(TensorDict({"state": torch.tensor([2])}, []))
    assert single["action"].shape == (4,) and single["plan_value"].shape == (4,)


def test_spec_mismatches_raise_clear_errors():
    nxt, rew, term, q = random_mdp(5, 3, seed=7)
    env = TableModelEnv(nxt, rew, term)
    root = TensorDict({"observation": torch.zeros(2, 1)}, [2])
    with pytest.raises(KeyError, match=r"lacks the model env's state keys \['state'\]"):
        tree_search(root, env, q_module(q), depth=1, gamma=0.9)
    root = TensorDict({"state": torch.zeros(2, 1, dtype=torch.int64)}, [2])
    with pytest.raises(ValueError, match="writes 'action_value' with 4 action values, but the model env has 3"):
        tree_search(root, env, q_module(torch.zeros(5, 4)), depth=1, gamma=0.9)
    with pytest.raises(ValueError, match="must be batch-unlocked"):
        TreeSearchPolicy(GoldfishEnv(batch_size=[2]), q_module(q), depth=1)
