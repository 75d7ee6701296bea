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


@pytest.mark.parametrize("double", [False, True])
@pytest.mark.parametrize("optim", ["sgd", "adam"])
def test_each_ensemble_member_updates_as_if_trained_alone(optim, double):
    K, gamma = 4, 0.99
    ens = StackedEnsemble(make_member, seeds=[3, 1, 4, 1])
    learner = EnsembleDQN(ens, gamma=gamma, lr=0.05, momentum=0.9, optim=optim, double=double)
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
                tq = targets[k](b["next", "observation"])
                if double:  # the target net's value of the online net's greedy action (van Hasselt et al.)
                    nq = tq.gather(-1, alone[k](b["next", "observation"]).argmax(-1, keepdim=True)).squeeze(-1)
                else:
                    nq = tq.max(-1).values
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


def _mlp_of(cells, activation=nn.ReLU):
    def make():
        layers, width = [], 2
        for h in cells:
            layers += [nn.Linear(width, h), activation()]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, 4))
    return make


@pytest.mark.parametrize("cells,double", [([50], False), ([32, 16], False), ([50], True)])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("momentum", [0.9, 0.0])
def test_the_hand_written_sgd_step_is_autograd_and_torch_sgd_to_the_bit(cells, double, reduction, momentum):
    # update_from's fast path (no autograd) against loss_from + backward + torch.optim.SGD,
    # over 30 steps with target syncs, on the study's raw integer coordinates.
    fast_ens, ref_ens = StackedEnsemble(_mlp_of(cells), [0, 1, 2]), StackedEnsemble(_mlp_of(cells), [0, 1, 2])
    fast = EnsembleDQN(fast_ens, gamma=0.99, lr=1e-3, momentum=momentum, reduction=reduction, double=double)
    ref = EnsembleDQN(ref_ens, gamma=0.99, lr=1e-3, momentum=momentum, reduction=reduction, double=double)
    g = torch.Generator().manual_seed(0)
    for step in range(30):
        obs, nxt = torch.randint(0, 10, (3, 64, 2), generator=g).float(), torch.randint(0, 10, (3, 64, 2), generator=g).float()
        act, rew, term = torch.randint(4, (3, 64), generator=g), torch.randn(3, 64, generator=g), torch.rand(3, 64, generator=g) < 0.1
        loss = fast.update_from(obs, act, nxt, rew, term)
        assert fast._manual  # (the fast path ran)
        assert torch.equal(loss, ref.step(ref.loss_from(obs, act, nxt, rew, term)))
        if step % 10 == 9:
            fast.sync_target()
            ref.sync_target()
    for (key, a), b in zip(fast_ens.params.items(True, True), ref_ens.params.values(True, True)):
        assert torch.equal(a, b), key
        assert torch.equal(a.grad, b.grad), key  # .grad as autograd leaves it
    assert not torch.equal(fast_ens.params.detach()["0", "weight"], StackedEnsemble(_mlp_of(cells), [0, 1, 2]).params["0", "weight"])


def test_networks_the_hand_written_step_does_not_cover_go_through_autograd():
    for make, optim in ((_mlp_of([8], nn.Tanh), "sgd"), (_mlp_of([8]), "adam")):
        ens = StackedEnsemble(make, [0, 1])
        learner = EnsembleDQN(ens, gamma=0.99, lr=1e-2, momentum=0.9, optim=optim)
        before = ens.params.detach().clone()
        learner.update(_batch(2, 16, seed=0))
        assert learner._manual is False
        assert not torch.equal(ens.params["0", "weight"], before["0", "weight"])
