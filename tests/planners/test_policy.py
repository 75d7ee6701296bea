"""TreeSearchPolicy: the keys it reads and writes, set_keys, and its construction-time spec checks."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Categorical, Composite
from torchrl.modules import QValueActor

from gats_rl.envs import GoldfishEnv
from gats_rl.planners import TreeSearchPolicy, tree_search
from gats_rl.planners.dyna import DynaQStage, LeafNodes, transition_keys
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


class RenamedQ(TensorDictModule):
    """A user's value module with its own key names: reads "s", writes "q_values"."""

    def __init__(self, q_table):
        super().__init__(lambda s: q_table[s.squeeze(-1)], in_keys=["s"], out_keys=["q_values"])


class RenamedTableEnv(TableModelEnv):
    """A user's ModelBasedEnvBase whose state is "s" rather than "state"."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.observation_spec = Composite(s=self.observation_spec["state"].clone())

    def _reset(self, tensordict=None, **kwargs):
        out = super()._reset(tensordict.rename_key_("s", "state") if tensordict is not None else None)
        return out.rename_key_("state", "s")

    def _step(self, tensordict):
        return super()._step(tensordict.clone(False).rename_key_("s", "state")).rename_key_("state", "s")


def test_set_keys_swaps_in_a_users_value_module_and_model_env():
    """Only keys change: a user's env and value module with other names, composed by
    ``set_keys``, give the same Xi and actions as the defaults."""
    nxt, rew, term, q = random_mdp(6, 3, seed=3)
    reference = TreeSearchPolicy(TableModelEnv(nxt, rew, term), q_module(q), depth=2, gamma=0.9)
    ref = reference(TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6]))
    policy = TreeSearchPolicy(RenamedTableEnv(nxt, rew, term), RenamedQ(q), depth=2, gamma=0.9)
    assert policy.state_keys == ["s"]
    policy.set_keys(action_value="q_values", action="act", plan_value="xi", chosen_plan_value="best_xi")
    assert policy.in_keys == ["s"] and policy.out_keys == ["act", "xi", "best_xi"]
    out = policy(TensorDict({"s": torch.arange(6).unsqueeze(-1)}, [6]))
    torch.testing.assert_close(out["xi"], ref["plan_value"])
    assert torch.equal(out["act"], ref["action"]) and "plan_value" not in out.keys()
    torch.testing.assert_close(out["best_xi"], ref["chosen_plan_value"])
    with pytest.raises(ValueError, match=r"unknown key name\(s\) \['q_value'\]; accepted: \['action', 'action_value'"):
        policy.set_keys(q_value="q")


def test_value_module_reading_keys_the_env_lacks_is_refused_at_construction():
    nxt, rew, term, q = random_mdp(5, 3, seed=7)
    with pytest.raises(ValueError, match=r"the value module reads \['s'\], which the model env TableModelEnv does not "
                                         r"provide: its state keys are \[\], its observation keys \['state'\]"):
        TreeSearchPolicy(TableModelEnv(nxt, rew, term), RenamedQ(q), depth=1)


def test_value_module_of_another_action_count_is_refused_at_construction():
    """A QValueActor carries its action spec: 4 actions against a 3-action model env fails at once."""
    nxt, rew, term, _ = random_mdp(5, 3, seed=7)
    env = TableModelEnv(nxt, rew, term)
    net = TensorDictModule(torch.nn.Embedding(5, 4), in_keys=["state"], out_keys=["action_value"])
    q4 = QValueActor(net, in_keys=["state"], spec=Categorical(4))
    with pytest.raises(ValueError, match=r"the value module scores 4 actions, but the model env TableModelEnv has 3"):
        TreeSearchPolicy(env, q4, depth=1)


def test_the_tree_is_an_output_that_the_dyna_stage_consumes():
    """With ``return_tree`` the planner writes its levels under "search_tree"; a
    DynaQStage after it stores the picks and removes the tree from the tensordict."""
    nxt, rew, term, q = random_mdp(6, 3, seed=1)
    env = TableModelEnv(nxt, rew, term)
    planner = TreeSearchPolicy(env, q_module(q), depth=2, gamma=0.9, return_tree=True)
    assert planner.out_keys[-1] == "search_tree"
    root = TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6])
    levels = planner(root.clone()).get_non_tensor("search_tree")
    assert [lvl.shape[0] for lvl in levels] == [6 * 3, int((~term[torch.arange(6)].reshape(-1)).sum()) * 3]
    stored = []
    policy = TensorDictSequential(planner, DynaQStage(LeafNodes(num=5), stored.append, keys=transition_keys(["state"])))
    out = policy(root.clone())
    assert "search_tree" not in out.keys(True) and out["action"].shape == (6,)
    assert len(stored) == 1 and stored[0].shape == (5,)
    s, a = stored[0]["state"].squeeze(-1), stored[0]["action"]
    assert torch.equal(stored[0]["next", "reward"].squeeze(-1), rew[s, a])  # true transitions of the model


def test_planning_switch_keeps_the_planners_keys_in_a_collectors_batches():
    """A TorchRL collector fixes its batch's keys from one policy call at construction,
    while the switch is off: the planner's outputs must still reach the batches once it
    is on. Before, ``plan_value`` holds Q (the depth-0 tree); after, the planner's Xi."""
    from torchrl.collectors import Collector

    from gats_rl.envs import GoldfishLayout, TrueModelEnv
    from gats_rl.planners import PlanningSwitch

    layout = GoldfishLayout()
    env = GoldfishEnv(layout=layout, batch_size=[2])
    q = QValueActor(torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4)),
                    in_keys=["observation"], spec=env.action_spec_unbatched)
    planner = TreeSearchPolicy(TrueModelEnv.from_goldfish(layout), q, depth=2, gamma=0.9)
    switch = PlanningSwitch(q, planner)
    collector = Collector(env, switch, frames_per_batch=8, total_frames=32)
    for i, batch in enumerate(collector):
        flat = batch.reshape(-1)
        assert {"plan_value", "chosen_plan_value"} <= set(flat.keys())
        states = flat.select("observation", "position").clone()
        if i == 0:
            expected = q(states)["action_value"]
        else:
            expected = tree_search(states, planner.model_env, q, depth=2, gamma=0.9).values
        torch.testing.assert_close(flat["plan_value"], expected)
        torch.testing.assert_close(flat["chosen_plan_value"], expected.max(-1, keepdim=True).values)
        assert torch.equal(flat["action"].reshape(-1), expected.argmax(-1))
        switch.set_active(True)  # off for the first batch, on from the second
    assert i == 3
    collector.shutdown()
