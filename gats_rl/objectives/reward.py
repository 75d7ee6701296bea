"""The reward predictor's loss (cross-entropy over the clipped-reward classes), its
metrics and optimiser, as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from gats_rl.models import (
    REWARD_CLASSES,
    RewardPredictor,
    reward_to_class,
)
from gats_rl.objectives.common import unwrap_network

__all__ = ["RewardPredictorLoss", "make_reward_predictor_optimizer", "reward_metrics"]


def reward_metrics(prediction: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Classification metrics of the reward predictor.

    Args:
        prediction: logits/probabilities ``[N, 3]`` or predicted class indices ``[N]``.
        target: true rewards (float, any sign-valued; ``[N]`` or ``[N, 1]``) or class
            indices (integer ``[N]``).

    Returns:
        ``mistakes_per_1000``: wrong predictions per 1,000 transitions;
        ``recall``: ``[3]`` per-class recall (NaN for a class absent from ``target``);
        ``confusion``: ``[3, 3]`` counts, rows = true class, columns = predicted;
        ``accuracy``.
    """
    pred = prediction.argmax(-1) if prediction.is_floating_point() and prediction.ndim >= 2 else prediction
    pred = pred.reshape(-1).long()
    tgt = target if not target.is_floating_point() else reward_to_class(target)
    tgt = tgt.reshape(-1).long()
    n = len(REWARD_CLASSES)
    confusion = torch.bincount(tgt * n + pred, minlength=n * n).reshape(n, n)
    support = confusion.sum(1)
    recall = confusion.diagonal().double() / support.double()  # 0/0 -> NaN for absent classes
    wrong = (pred != tgt).sum()
    total = max(tgt.numel(), 1)
    return {
        "mistakes_per_1000": wrong.double() * 1000.0 / total,
        "recall": recall,
        "confusion": confusion,
        "accuracy": 1.0 - wrong.double() / total,
    }


class RewardPredictorLoss(LossModule):
    """Cross-entropy of the reward predictor over the 3 clipped-reward classes.

    Reads (keys settable with ``set_keys``) ``"pixels"`` (state stack ``[B, 4, H, W]``),
    ``"action"`` (categorical or one-hot), ``("next", "pixels")`` (next frame or next
    stack) and the true reward ``("next", "reward")`` (``[B, 1]``; its sign is the class).
    Writes ``loss_reward`` and diagnostics ``accuracy``, ``mistakes_per_1000``. When the
    batch holds ``"reward_logit_adjustment"`` (``[B, 3]``, e.g. the log prior ratio of a
    class-resampled batch from :func:`~gats_rl.data.sample_reward_classes`), the
    cross-entropy is taken on ``logits + adjustment``, so the RP's own logits keep the
    class priors of the unresampled data (logit adjustment, Menon et al. 2021).

    Args:
        reward_predictor: a :class:`RewardPredictor` (or a ``TensorDictModule`` around one).
        class_weights: optional ``[3]`` cross-entropy weights (reward events are rare).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pixels (NestedKey): state stack. Defaults to ``"pixels"``.
            action (NestedKey): action. Defaults to ``"action"``.
            next_pixels (NestedKey): next frame/stack. Defaults to ``("next", "pixels")``.
            reward (NestedKey): true reward. Defaults to ``("next", "reward")``.
            logit_adjustment (NestedKey): optional per-class offsets added to the logits
                in the loss only. Defaults to ``"reward_logit_adjustment"``.
        """

        pixels: NestedKey = "pixels"
        action: NestedKey = "action"
        next_pixels: NestedKey = ("next", "pixels")
        reward: NestedKey = ("next", "reward")
        logit_adjustment: NestedKey = "reward_logit_adjustment"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_reward", "accuracy", "mistakes_per_1000"]

    def __init__(self, reward_predictor: RewardPredictor | TensorDictModule, *,
                 class_weights: torch.Tensor | None = None):
        super().__init__()
        self.reward_predictor = unwrap_network(reward_predictor)
        if class_weights is not None:
            class_weights = torch.as_tensor(class_weights, dtype=torch.float32)
        self.register_buffer("class_weights", class_weights)

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.pixels, k.action, k.next_pixels, k.reward]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        logits = self.reward_predictor(tensordict.get(k.pixels), tensordict.get(k.action),
                                       tensordict.get(k.next_pixels))
        target = reward_to_class(tensordict.get(k.reward)).reshape(-1)
        logits = logits.reshape(-1, logits.shape[-1])
        adjustment = tensordict.get(k.logit_adjustment, None)
        fit = logits if adjustment is None else logits + adjustment.reshape(logits.shape).to(logits.dtype)
        loss = nn.functional.cross_entropy(fit, target, weight=self.class_weights)
        with torch.no_grad():
            wrong = (logits.argmax(-1) != target).float().mean()
        return TensorDict({"loss_reward": loss, "accuracy": 1.0 - wrong, "mistakes_per_1000": wrong * 1000.0},
                          batch_size=[])


def make_reward_predictor_optimizer(reward_predictor: nn.Module | RewardPredictorLoss, *, lr: float = 1e-4,
                                    betas: tuple[float, float] = (0.5, 0.999), weight_decay: float = 0.0):
    """Adam for the RP. The paper gives no RP optimiser; this reuses the GDM generator's
    Adam settings without weight decay."""
    if isinstance(reward_predictor, RewardPredictorLoss):
        reward_predictor = reward_predictor.reward_predictor
    return torch.optim.Adam(unwrap_network(reward_predictor).parameters(), lr=lr, betas=betas, weight_decay=weight_decay)


