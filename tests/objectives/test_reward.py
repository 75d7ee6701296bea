"""RewardPredictorLoss and reward metrics; the RP learns reward events."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from gats_rl.models import (
    RewardPredictor,
    class_to_reward,
    make_reward_predictor_module,
    reward_to_class,
)
from gats_rl.objectives import (
    RewardPredictorLoss,
    make_reward_predictor_optimizer,
    reward_metrics,
)
from tests.helpers import (
    NA,
    _frames,
    collect,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- RP, metrics, Q'
def test_reward_metrics():
    tgt = torch.tensor([-1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    pred = torch.tensor([0, 0, 1, 1, 2, 2, 2, 2, 1, 1])  # class indices
    m = reward_metrics(pred, tgt)
    assert torch.equal(m["confusion"], torch.tensor([[2, 0, 0], [0, 3, 1], [0, 1, 3]]))
    assert torch.allclose(m["recall"], torch.tensor([1.0, 0.75, 0.75], dtype=torch.float64))
    assert m["mistakes_per_1000"].item() == pytest.approx(200.0)
    logits = torch.nn.functional.one_hot(pred, 3).float()
    assert torch.equal(reward_metrics(logits, reward_to_class(tgt))["confusion"], m["confusion"])
    assert torch.isnan(reward_metrics(torch.tensor([1]), torch.tensor([0.0]))["recall"][0])


@pytest.mark.parametrize("one_hot", [False, True])
def test_reward_predictor_loss_keys(one_hot):
    rp = RewardPredictor(NA, num_cells=(8, 16, 16), hidden=(16,))
    a = torch.randint(0, NA, (6,))
    if one_hot:
        a = torch.nn.functional.one_hot(a, NA).bool()
    td = TensorDict({"obs": _frames(6), "a": a, "nxt": _frames(6)[:, 0], "r": torch.tensor([-1.0, 0, 1, 0, 0, 1])},
                    [6])
    loss = RewardPredictorLoss(make_reward_predictor_module(NA, predictor=rp)[0], class_weights=[1.0, 0.1, 1.0])
    loss.set_keys(pixels="obs", action="a", next_pixels="nxt", reward="r")
    out = loss(td)
    assert set(out.keys()) == {"loss_reward", "accuracy", "mistakes_per_1000"}
    out["loss_reward"].backward()
    assert all(p.grad is not None for p in rp.parameters())
    assert make_reward_predictor_optimizer(loss).param_groups[0]["lr"] == 1e-4


def test_a_logit_adjustment_in_the_batch_shifts_the_loss_and_not_the_prediction():
    """With ``"reward_logit_adjustment"`` in the batch, the loss is the cross-entropy of
    ``logits + adjustment``; the RP's own logits are untouched."""
    torch.manual_seed(0)
    rp = RewardPredictor(NA, num_cells=(8, 16, 16), hidden=(16,))
    td = TensorDict({"pixels": _frames(6), "action": torch.randint(0, NA, (6,)),
                     ("next", "pixels"): _frames(6)[:, 0],
                     ("next", "reward"): torch.tensor([-1.0, 0, 1, 0, 0, 1])[:, None]}, [6])
    loss = RewardPredictorLoss(rp)
    with torch.no_grad():
        logits = rp(td["pixels"], td["action"], td["next", "pixels"])
    target = torch.tensor([0, 1, 2, 1, 1, 2])
    plain = loss(td)["loss_reward"]
    assert torch.allclose(plain, torch.nn.functional.cross_entropy(logits, target))
    adj = torch.tensor([2.0, -1.0, 0.5]).expand(6, 3)
    td["reward_logit_adjustment"] = adj
    adjusted = loss(td)["loss_reward"]
    assert torch.allclose(adjusted, torch.nn.functional.cross_entropy(logits + adj, target))
    assert not torch.allclose(adjusted, plain)


def test_reward_predictor_learns_reward_events():
    """Class-balanced batches of 3 x 16, 400 Adam(1e-3) steps, reduced conv widths."""
    torch.manual_seed(0)
    train = collect(10_000, seed=0, keep_zero=0.3)
    test = collect(10_000, seed=5, policy_seed=7, keep_zero=0.3)
    cls = reward_to_class(train["next", "reward"])
    rp = RewardPredictor(NA, num_cells=(16, 32, 32), hidden=(64,))
    loss = RewardPredictorLoss(rp)
    opt = make_reward_predictor_optimizer(loss, lr=1e-3)
    rng = torch.Generator().manual_seed(0)
    by_class = [torch.nonzero(cls == i).squeeze(-1) for i in range(3)]
    assert min(len(b) for b in by_class) > 50
    for _ in range(400):
        idx = torch.cat([b[torch.randint(len(b), (16,), generator=rng)] for b in by_class])
        out = loss(train[idx])
        opt.zero_grad()
        out["loss_reward"].backward()
        opt.step()
    mod = make_reward_predictor_module(NA, predictor=rp)
    with torch.no_grad():
        pred = mod(test.clone())
    m = reward_metrics(pred["reward_logits"], test["next", "reward"])
    print(f"RP held-out recall {m['recall'].tolist()}, mistakes/1000 {m['mistakes_per_1000'].item():.2f}, "
          f"confusion {m['confusion'].tolist()}")
    assert (m["recall"] >= 0.95).all(), m
    assert torch.equal(pred["reward"].squeeze(-1), class_to_reward(pred["reward_logits"].argmax(-1)))
