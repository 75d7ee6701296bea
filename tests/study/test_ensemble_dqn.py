"""EnsembleDQN: each member updates as if trained alone."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from gats_rl.study.ensemble import StackedEnsemble
from gats_rl.study.ensemble_dqn import EnsembleDQN
from tests.helpers import make_member


def _batch(K, B, seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.rand(K, B, 2, generator=g), "action": torch.randint(4, (K, B), generator=g),
        ("next", "observation"): torch.rand(K, B, 2, generator=g), ("next", "reward"): torch.randn(K, B, 1, generator=g),
        ("next", "terminated"): torch.rand(K, B, 1, generator=g) < 0.2,
    }, [K, B])


@pytest.mark.parametrize("optim", ["sgd", "adam"])
def test_each_ensemble_member_updates_as_if_trained_alone(optim):
    K, gamma = 4, 0.99
    ens = StackedEnsemble(make_member, seeds=[3, 1, 4, 1])
    learner = EnsembleDQN(ens, gamma=gamma, lr=0.05, momentum=0.9, optim=optim)
    alone = [ens.member(k) for k in range(K)]
    targets = [copy.deepcopy(net) for net in alone]
    opts = [torch.optim.SGD(n.parameters(), lr=0.05, momentum=0.9) if optim == "sgd" else
            torch.optim.Adam(n.parameters(), lr=0.05) for n in alone]
    for step in range(3):  # several steps, so momentum / Adam state matters too
        batch = _batch(K, 16, seed=step)
        learner.update(batch)
        for k in range(K):
            b = batch[k]
            q = alone[k](b["observation"]).gather(-1, b["action"].unsqueeze(-1)).squeeze(-1)
            with torch.no_grad():
                nq = targets[k](b["next", "observation"]).max(-1).values
                y = b["next", "reward"].squeeze(-1) + gamma * (~b["next", "terminated"].squeeze(-1)) * nq
            loss = nn.functional.smooth_l1_loss(q, y)
            opts[k].zero_grad()
            loss.backward()
            opts[k].step()
    for k in range(K):
        for (name, p_alone), p_ens in zip(alone[k].named_parameters(), ens.member(k).parameters()):
            torch.testing.assert_close(p_ens, p_alone, atol=1e-5, rtol=1e-5, msg=f"member {k} {name}")
    # members with the same seed saw different batches, so they differ now
    assert not torch.equal(ens.member(1)[0].weight, ens.member(3)[0].weight)
