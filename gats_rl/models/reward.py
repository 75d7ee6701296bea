"""The reward predictor (RP) of GATS: a classifier of a transition's clipped reward.

:class:`RewardPredictor` reads ``(state stack, action, next frame)`` and returns logits
over :data:`REWARD_CLASSES` = (-1, 0, 1); :func:`make_reward_predictor_module` wraps it
with configurable keys. The paper gives no RP architecture: this one is Nature-DQN sized.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, ConvNet

from gats_rl.conversions import action_sequence, frames_to_gdm

__all__ = [
    "REWARD_CLASSES",
    "RewardPredictor",
    "reward_to_class",
    "class_to_reward",
    "make_reward_predictor_module",
]

#: The clipped rewards the RP classifies, in class-index order.
REWARD_CLASSES = (-1.0, 0.0, 1.0)


def reward_to_class(reward: torch.Tensor) -> torch.Tensor:
    """Rewards -> class indices of :data:`REWARD_CLASSES` (the sign: <0 -> 0, 0 -> 1,
    >0 -> 2), dropping a trailing singleton dim; raw Atari rewards are clipped first."""
    if reward.ndim > 0 and reward.shape[-1] == 1:
        reward = reward.squeeze(-1)
    return (torch.sign(reward).long() + 1)


def class_to_reward(cls: torch.Tensor) -> torch.Tensor:
    """Class indices -> float rewards in {-1, 0, 1}."""
    return cls.float() - 1.0


class RewardPredictor(nn.Module):
    """Classifies a transition's clipped reward into {-1, 0, 1} (:data:`REWARD_CLASSES`).

    A Nature-DQN-sized CNN (TorchRL ``ConvNet``: 32x8x8/4, 64x4x4/2, 64x3x3/1) over the
    5-channel stack ``(state frames, next frame)``, then an ``MLP`` whose input is the
    conv features concatenated with the one-hot action, with 3 logits out.

    ``forward(frames, action, next_frame)``: ``frames`` ``[*B, 4, H, W]``; ``action``
    categorical ``[*B]``/``[*B, 1]`` or one-hot ``[*B, A]``; ``next_frame`` the next
    frame ``[*B, H, W]``/``[*B, 1, H, W]`` or the whole next stack ``[*B, 4, H, W]``
    (its newest frame is used). uint8 or [-1, 1]. Returns logits ``[*B, 3]``.

    A plain ``nn.Module`` on tensors; :func:`make_reward_predictor_module` wraps it to
    read ``"pixels"``/``"action"``/``("next", "pixels")`` and write ``"reward_logits"``,
    ``"reward_probs"`` and ``"reward"`` by default.
    """

    def __init__(self, num_actions: int, frames: int = 4, *, frame_size: int = 84,
                 num_cells: Sequence[int] = (32, 64, 64), hidden: Sequence[int] = (256,),
                 action_encoding: str = "auto"):
        super().__init__()
        self.num_actions = num_actions
        self.frames = frames
        self.action_encoding = action_encoding
        self.features = ConvNet(in_features=frames + 1, num_cells=list(num_cells), kernel_sizes=[8, 4, 3],
                                strides=[4, 2, 1], activation_class=nn.ReLU)
        with torch.no_grad():
            n_flat = self.features(torch.zeros(1, frames + 1, frame_size, frame_size)).shape[-1]
        self.head = MLP(in_features=n_flat + num_actions, out_features=len(REWARD_CLASSES),
                        num_cells=list(hidden), activation_class=nn.ReLU)

    def forward(self, frames: torch.Tensor, action: torch.Tensor, next_frame: torch.Tensor) -> torch.Tensor:
        x = frames_to_gdm(frames)
        nxt = frames_to_gdm(next_frame)
        if nxt.ndim == x.ndim - 1:
            nxt = nxt.unsqueeze(-3)
        nxt = nxt[..., -1:, :, :]  # a whole next stack: keep its newest frame
        batch_shape = x.shape[:-3]
        x = torch.cat([x, nxt.to(x.dtype)], -3).reshape(-1, self.frames + 1, *x.shape[-2:])
        acts = action_sequence(action, self.num_actions, 1, batch_shape, self.action_encoding)
        h = self.features(x)
        logits = self.head(torch.cat([h, acts.reshape(x.shape[0], -1).to(h.dtype)], -1))
        return logits.reshape(*batch_shape, len(REWARD_CLASSES))


class _RewardHead(nn.Module):
    """logits -> (probs, expected reward of the argmax class as float [*B, 1])."""

    def forward(self, logits: torch.Tensor):
        probs = logits.softmax(-1)
        reward = class_to_reward(logits.argmax(-1)).unsqueeze(-1)
        return probs, reward


def make_reward_predictor_module(
    num_actions: int,
    *,
    in_keys: Sequence[NestedKey] = ("pixels", "action", ("next", "pixels")),
    out_keys: Sequence[NestedKey] = ("reward_logits", "reward_probs", "reward"),
    predictor: RewardPredictor | None = None,
    **kwargs,
) -> TensorDictSequential:
    """A ``TensorDictSequential`` around :class:`RewardPredictor`.

    Reads ``in_keys`` = (state stack, action categorical/one-hot, next frame or next
    stack); writes ``out_keys`` = (logits ``[*B, 3]``, softmax probabilities ``[*B, 3]``,
    predicted reward ``[*B, 1]``: the float -1/0/1 of the argmax class). The defaults
    read a TorchRL transition (``("next", "pixels")``); for generated frames pass e.g.
    ``in_keys=("pixels", "action", "next_frame")``. The predicted ``"reward"`` goes to
    the root, so it does not clash with the true ``("next", "reward")`` of a sample.
    """
    net = predictor if predictor is not None else RewardPredictor(num_actions, **kwargs)
    logits_key, probs_key, reward_key = out_keys
    return TensorDictSequential(
        TensorDictModule(net, in_keys=list(in_keys), out_keys=[logits_key]),
        TensorDictModule(_RewardHead(), in_keys=[logits_key], out_keys=[probs_key, reward_key]),
    )
