"""QPrimeLoss trains Q' only."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical

from gats_rl.models import (
    frames_to_gdm,
    make_nature_q_network,
)
from gats_rl.objectives import (
    QPrimeLoss,
    make_q_prime_optimizer,
)
from tests.helpers import (
    NA,
    _frames,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


def test_qprime_loss_trains_only_q_prime():
    spec = Categorical(NA)
    q = make_nature_q_network(spec)
    qp = make_nature_q_network(spec)
    loss = QPrimeLoss(qp, q)
    opt = make_q_prime_optimizer(loss)
    h = opt.param_groups[0]
    assert (h["lr"], h["betas"], h["weight_decay"]) == (1e-4, (0.5, 0.999), 0.0)
    assert {id(p) for p in h["params"]} == {id(p) for p in qp.parameters()}
    real = _frames(8)
    td = TensorDict({"pixels": real, "generated_pixels": frames_to_gdm(real) + 0.01 * torch.randn(8, 4, 84, 84)},
                    [8])
    first = None
    for _ in range(15):
        out = loss(td)
        first = first if first is not None else out["loss_q_prime"].item()
        opt.zero_grad()
        out["loss_q_prime"].backward()
        opt.step()
    assert all(p.grad is None for p in q.parameters())
    assert loss(td)["loss_q_prime"].item() < 0.5 * first
    loss.set_keys(generated_pixels="gen")
    assert "gen" in loss.in_keys
