"""Q' (paper appendix "Q function on generated frames"): a second Q network fit, on
generated frames, to the values the DQN gives the matching real ones. A TorchRL
``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from gats_rl.models import (
    frames_from_gdm,
    frames_to_gdm,
)

__all__ = ["QPrimeLoss", "make_q_prime_optimizer"]


class QPrimeLoss(LossModule):
    """L2 between Q' on generated frames and the DQN's Q on the matching real frames.

    ``loss_q_prime = mean_{b, a} (Q'(x̂_b)[a] - Q(x_b)[a])^2`` with Q(x) detached: Q' learns
    to give generated states the values the DQN gives real ones (the paper's "Q function
    on generated frames"); the DQN itself is not trained here.

    Reads (keys settable with ``set_keys``) ``"pixels"`` (the real stack, fed to the
    DQN under its own in_key) and ``"generated_pixels"`` (the generated stack for the
    same state, fed to Q' under its in_key). Generated frames in [-1, 1] are converted
    to the real frames' dtype first (uint8 for Atari), so Q' sees the format the DQN
    sees. Both networks write ``"action_value"`` (``action_value`` key).
    Writes ``loss_q_prime`` and ``q_gap`` (mean ``|Q'(x̂) - Q(x)|``).

    Args:
        q_prime_network: a ``TensorDictModule`` (e.g. a ``QValueActor``) trained here.
        q_network: the DQN's ``TensorDictModule``; kept in eval-style ``no_grad``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pixels (NestedKey): real frame stack. Defaults to ``"pixels"``.
            generated_pixels (NestedKey): generated frame stack. Defaults to ``"generated_pixels"``.
            action_value (NestedKey): where both networks write their values. Defaults to ``"action_value"``.
        """

        pixels: NestedKey = "pixels"
        generated_pixels: NestedKey = "generated_pixels"
        action_value: NestedKey = "action_value"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_q_prime", "q_gap"]

    def __init__(self, q_prime_network: TensorDictModuleBase, q_network: TensorDictModuleBase):
        super().__init__()
        self.q_prime_network = q_prime_network
        self.q_network = q_network

    @property
    def in_keys(self):
        return [self.tensor_keys.pixels, self.tensor_keys.generated_pixels]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        real = tensordict.get(k.pixels)
        gen = tensordict.get(k.generated_pixels)
        if real.dtype == torch.uint8:
            gen = frames_from_gdm(gen)
        elif gen.dtype == torch.uint8:
            gen = frames_to_gdm(gen)
        bs = tensordict.batch_size
        with torch.no_grad():
            q_td = TensorDict({self.q_network.in_keys[0]: real}, bs)
            target = self.q_network(q_td).get(k.action_value)
        qp_td = TensorDict({self.q_prime_network.in_keys[0]: gen}, bs)
        pred = self.q_prime_network(qp_td).get(k.action_value)
        loss = (pred - target).pow(2).mean()
        return TensorDict({"loss_q_prime": loss, "q_gap": (pred - target).abs().mean().detach()}, batch_size=[])


def make_q_prime_optimizer(q_prime: nn.Module | QPrimeLoss, *, lr: float = 1e-4,
                           betas: tuple[float, float] = (0.5, 0.999), weight_decay: float = 0.0):
    """The paper's Q' optimiser: Adam(lr 1e-4, betas (0.5, 0.999), no weight decay).
    Given a :class:`QPrimeLoss`, only Q' is optimised (not the DQN it copies)."""
    if isinstance(q_prime, QPrimeLoss):
        q_prime = q_prime.q_prime_network
    return torch.optim.Adam(q_prime.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)
