"""Q' (paper appendix "Q function on generated frames"): a second Q network that sees
generated frames, fit to the DQN's values on the matching real ones, and bootstraps
the planner's leaves (which are generated)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from gats_rl.conversions import frames_from_gdm
from gats_rl.objectives.q_prime import QPrimeLoss, make_q_prime_optimizer

__all__ = ["QPrimeLearner"]


class QPrimeLearner:
    """Trains ``q_prime`` with :class:`~gats_rl.objectives.QPrimeLoss` and Adam.

    :meth:`update` reads a real replay batch (``"pixels"``, ``"action"``,
    ``("next", "pixels")``), builds the generated next stack (the real stack shifted by
    ``generator``'s frame) and steps Q' towards ``q`` on the real next stack.

    Args:
        q_prime: the Q' network; starts from ``q``'s weights.
        q: the DQN (not trained here).
        generator: the GDM generator network (``generator(pixels, action)``).
        lr, betas: Adam's (paper appendix: 1e-4, (0.5, 0.999)).
    """

    def __init__(self, q_prime: TensorDictModuleBase, q: TensorDictModuleBase, generator: nn.Module, *,
                 lr: float = 1e-4, betas=(0.5, 0.999)):
        q_prime.load_state_dict(q.state_dict())
        self.network, self.generator = q_prime, generator
        self.loss = QPrimeLoss(q_prime, q)
        self.optim = make_q_prime_optimizer(q_prime, lr=float(lr), betas=tuple(betas))

    def update(self, batch: TensorDictBase) -> float:
        """One Q' step; returns the mean ``|Q'(x̂) - Q(x)|`` of the batch."""
        with torch.no_grad():
            frame = self.generator(batch["pixels"], batch["action"])
            stack = torch.cat([batch["pixels"][:, 1:], frames_from_gdm(frame).unsqueeze(1)], 1)
        out = self.loss(TensorDict({"pixels": batch["next", "pixels"], "generated_pixels": stack}, batch.batch_size))
        self.optim.zero_grad(set_to_none=True)
        out["loss_q_prime"].backward()
        self.optim.step()
        return float(out["q_gap"])

    def state_dict(self) -> dict:
        return {"net": self.network.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.network.load_state_dict(state["net"])
        self.optim.load_state_dict(state["optim"])
