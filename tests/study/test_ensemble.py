"""EnsembleQValues reads each node's own member."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from gats_rl.study.ensemble import EnsembleQValues, StackedEnsemble
from tests.helpers import make_member


def test_ensemble_q_values_use_each_nodes_member():
    ens = StackedEnsemble(make_member, seeds=[0, 1, 2])
    obs = torch.rand(10, 2)
    member = torch.tensor([0, 1, 2, 2, 1, 0, 0, 1, 2, 0])
    out = EnsembleQValues(ens)(TensorDict({"observation": obs, "member": member.unsqueeze(-1)}, [10]))
    for i in range(10):
        torch.testing.assert_close(out["action_value"][i], ens.member(int(member[i]))(obs[i]), atol=1e-6, rtol=1e-6)
