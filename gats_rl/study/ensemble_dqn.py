"""DQN for a :class:`~gats_rl.models.StackedEnsemble`: ``K`` independent agents'
Q networks updated in one batched step (the Goldfish study runs its seeds this way)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from gats_rl.study.ensemble import StackedEnsemble

__all__ = ["EnsembleDQN"]


class EnsembleDQN:
    """DQN for ``K`` members at once: Huber TD loss (TD error clipped to +-1), a target
    copy synced every ``target_every`` updates' worth of steps, and SGD with momentum on
    the stacked parameters (elementwise, so each member's step is its own).

    ``reduction``: ``"mean"`` averages each member's loss over its batch; ``"sum"`` sums it,
    as the authors' notebook does (``current_value.backward(d_error)`` with the clamped TD
    error of each sample: a step ``batch`` times larger at the same lr). ``target``: the
    target network's initial parameters (default: a copy of the members'; the notebook
    starts from an independent random net until the first sync)."""

    def __init__(self, ensemble: StackedEnsemble, *, gamma: float, lr: float, momentum: float, optim: str = "sgd",
                 reduction: str = "mean", target=None):
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        self.ensemble, self.gamma, self.reduction = ensemble, gamma, reduction
        self.target = ensemble.frozen_params() if target is None else target.detach().clone()
        params = list(ensemble.parameters())
        if optim == "sgd":
            self.opt = torch.optim.SGD(params, lr=lr, momentum=momentum)
        elif optim == "adam":
            self.opt = torch.optim.Adam(params, lr=lr)
        else:
            raise ValueError(f"optim must be 'sgd' or 'adam', got {optim!r}")

    def loss(self, batch: TensorDict) -> torch.Tensor:
        """Per-member mean Huber loss ``[K]`` on a ``[K, B]`` batch (keys ``"observation"``,
        ``"action"``, ``("next", "observation")``, ``("next", "reward")``, ``("next", "terminated")``)."""
        return self.loss_from(batch["observation"], batch["action"], batch["next", "observation"],
                              batch["next", "reward"].squeeze(-1), batch["next", "terminated"].squeeze(-1))

    def loss_from(self, obs, action, next_obs, reward, terminated) -> torch.Tensor:
        """:meth:`loss` on plain tensors ``[K, B, ...]`` (reward and terminated ``[K, B]``)."""
        q = self.ensemble(obs)  # [K, B, A]
        q_sa = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            q_next = self.ensemble(next_obs, self.target).max(-1).values
            target = reward + self.gamma * (~terminated) * q_next
        per_sample = nn.functional.smooth_l1_loss(q_sa, target, reduction="none")
        return per_sample.mean(-1) if self.reduction == "mean" else per_sample.sum(-1)

    def update(self, batch: TensorDict) -> torch.Tensor:
        return self.step(self.loss(batch))

    def update_from(self, obs, action, next_obs, reward, terminated) -> torch.Tensor:
        """:meth:`update` on plain tensors (see :meth:`loss_from`)."""
        return self.step(self.loss_from(obs, action, next_obs, reward, terminated))

    def step(self, per_member: torch.Tensor) -> torch.Tensor:
        self.opt.zero_grad(set_to_none=True)
        per_member.sum().backward()
        self.opt.step()
        return per_member.detach()

    def sync_target(self) -> None:
        self.target = self.ensemble.frozen_params()
