"""Reward predictor module keys."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from gats_rl.models import (
    make_reward_predictor_module,
)
from tests.helpers import (
    NA,
    _frames,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_reward_predictor_module_keys(encoding):
    a = torch.randint(0, NA, (6,))
    if encoding == "one_hot":
        a = torch.nn.functional.one_hot(a, NA).bool()
    td = TensorDict({"pixels": _frames(6), "action": a, "next": {"pixels": _frames(6)}}, [6])
    mod = make_reward_predictor_module(NA)
    mod(td)
    assert td["reward_logits"].shape == (6, 3) and td["reward_probs"].shape == (6, 3)
    assert torch.allclose(td["reward_probs"].sum(-1), torch.ones(6))
    assert td["reward"].shape == (6, 1)
    assert torch.equal(td["reward"].squeeze(-1), td["reward_logits"].argmax(-1).float() - 1)
    # generated next frame in [-1, 1], custom keys
    mod2 = make_reward_predictor_module(NA, in_keys=("pixels", "action", "next_frame"),
                                        out_keys=("l", "p", "r_hat"), predictor=mod[0].module)
    td2 = TensorDict({"pixels": _frames(6), "action": a, "next_frame": torch.rand(6, 84, 84) * 2 - 1}, [6])
    mod2(td2)
    assert set(td2.keys()) >= {"l", "p", "r_hat"} and set(td2["r_hat"].unique().tolist()) <= {-1.0, 0.0, 1.0}
