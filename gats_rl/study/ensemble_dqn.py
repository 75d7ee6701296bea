"""DQN for a :class:`~gats_rl.models.StackedEnsemble`: ``K`` independent agents'
Q networks updated in one batched step (the Goldfish study runs its seeds this way)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from gats_rl.study.ensemble import StackedEnsemble

__all__ = ["EnsembleDQN", "flat_params", "load_flat_params"]


class EnsembleDQN:
    """DQN for ``K`` members at once: Huber TD loss (TD error clipped to +-1), a target
    copy synced every ``target_every`` updates' worth of steps, and SGD with momentum on
    the stacked parameters (elementwise, so each member's step is its own).

    ``reduction``: ``"mean"`` averages each member's loss over its batch; ``"sum"`` sums it,
    as the authors' notebook does (``current_value.backward(d_error)`` with the clamped TD
    error of each sample: a step ``batch`` times larger at the same lr). ``target``: the
    target network's initial parameters (default: a copy of the members'; the notebook
    starts from an independent random net until the first sync). ``double``: Double DQN's
    target (van Hasselt et al. 2016; the paper's value learner): the target net's value of
    the member's own greedy action at the next state, not the target net's max."""

    def __init__(self, ensemble: StackedEnsemble, *, gamma: float, lr: float, momentum: float, optim: str = "sgd",
                 reduction: str = "mean", target=None, double: bool = False):
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        self.ensemble, self.gamma, self.reduction, self.double = ensemble, gamma, reduction, bool(double)
        self.target = ensemble.frozen_params() if target is None else target.detach().clone()
        params = list(ensemble.parameters())
        self.opt_name, self.lr, self.momentum = optim, lr, momentum
        self._manual, self._bufs = None, None  # the hand-written SGD step (update_from) and its momentum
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
            q_next = self._next_value(next_obs)
            target = reward + self.gamma * (~terminated) * q_next
        per_sample = nn.functional.smooth_l1_loss(q_sa, target, reduction="none")
        return per_sample.mean(-1) if self.reduction == "mean" else per_sample.sum(-1)

    def update(self, batch: TensorDict) -> torch.Tensor:
        """One step on a ``[K, B]`` batch (the keys of :meth:`loss`); returns the per-member loss."""
        return self.update_from(batch["observation"], batch["action"], batch["next", "observation"],
                                batch["next", "reward"].squeeze(-1), batch["next", "terminated"].squeeze(-1))

    def update_from(self, obs, action, next_obs, reward, terminated) -> torch.Tensor:
        """:meth:`update` on plain tensors (see :meth:`loss_from`). For an MLP of Linear and
        ReLU layers under SGD, by :meth:`_mlp_sgd_update`: the same step without autograd."""
        if self._manual is None:
            leaves = self.ensemble.mlp_leaves()
            self._manual = (self.opt_name == "sgd" and leaves is not None
                            and all(isinstance(x, tuple) or isinstance(x, nn.ReLU) for x in leaves))
        if self._manual:
            return self._mlp_sgd_update(obs, action, next_obs, reward, terminated)
        return self.step(self.loss_from(obs, action, next_obs, reward, terminated))

    @torch.no_grad()
    def _mlp_sgd_update(self, obs, action, next_obs, reward, terminated) -> torch.Tensor:
        # Autograd's step written out: its graph bookkeeping and the optimiser's per-tensor
        # loop were ~80% of an update on the study's 2-50-4 MLP (issue 27's profile). Each
        # gradient is computed as autograd's backward of the same forward computes it
        # (baddbmm, gather, smooth L1 with beta 1, mean or sum), then the SGD momentum
        # step torch.optim.SGD takes (buf = m * buf + g; p -= lr * buf). A test checks
        # it against autograd + torch.optim.SGD.
        leaves = self.ensemble.mlp_leaves()
        inputs, h = [], obs
        for layer in leaves:  # the forward, keeping each Linear's input and each ReLU's output
            if isinstance(layer, tuple):
                inputs.append(h)
                weight, bias = layer
                h = torch.bmm(h, weight.transpose(1, 2)) if bias is None else \
                    torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2))
            else:
                h = torch.relu(h)
                inputs.append(h)
        q = h
        q_sa = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        q_next = self._next_value(next_obs)
        target = reward + self.gamma * (~terminated) * q_next
        diff = q_sa - target
        per_sample = nn.functional.smooth_l1_loss(q_sa, target, reduction="none")
        per_member = per_sample.mean(-1) if self.reduction == "mean" else per_sample.sum(-1)
        # d smooth_l1 / d q_sa with beta 1 is clamp(diff, -1, 1); the mean's 1 / B.
        g = diff.clamp(-1.0, 1.0)
        if self.reduction == "mean":
            g = g / diff.shape[-1]
        grad = torch.zeros_like(q).scatter_(-1, action.unsqueeze(-1), g.unsqueeze(-1))
        grads = []
        for layer, x in zip(reversed(leaves), reversed(inputs)):
            if not isinstance(layer, tuple):  # x is the ReLU's output
                grad = torch.ops.aten.threshold_backward(grad, x, 0)  # (ReLU's own backward: one op)
                continue
            weight, bias = layer
            grads.append((torch.bmm(x.transpose(1, 2), grad).transpose(1, 2),
                          None if bias is None else grad.sum(1)))
            if x is not obs:
                grad = torch.bmm(grad, weight)
        params, gs = [], []
        for (weight, bias), (g_w, g_b) in zip([x for x in leaves if isinstance(x, tuple)], reversed(grads)):
            params.append(weight)
            gs.append(g_w)
            if bias is not None:
                params.append(bias)
                gs.append(g_b)
        for p, g_ in zip(params, gs):  # .grad as after autograd's backward
            p.grad = g_
        if not self.momentum:
            torch._foreach_add_(params, gs, alpha=-self.lr)
            return per_member
        if self._bufs is None:  # torch.optim.SGD's first step: buf = grad
            self._bufs = [g_.clone() for g_ in gs]
        else:
            torch._foreach_mul_(self._bufs, self.momentum)
            torch._foreach_add_(self._bufs, gs)
        torch._foreach_add_(params, self._bufs, alpha=-self.lr)
        return per_member

    def _next_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """The bootstrap ``[K, B]``: the target net's max (DQN), or its value of the online
        net's first best action (Double DQN)."""
        target_q = self.ensemble(next_obs, self.target)
        if not self.double:
            return target_q.max(-1).values
        best = self.ensemble(next_obs).argmax(-1, keepdim=True)
        return target_q.gather(-1, best).squeeze(-1)

    def step(self, per_member: torch.Tensor) -> torch.Tensor:
        self.opt.zero_grad(set_to_none=True)
        per_member.sum().backward()
        self.opt.step()
        return per_member.detach()

    def sync_target(self) -> None:
        self.target = self.ensemble.frozen_params()

    def state_dict(self) -> dict:
        """The learner's state as plain tensors (``torch.load(weights_only=True)`` reads it):
        the target's parameters, the hand-written step's momentum and the optimiser's state.
        The members' own parameters are the ensemble's (:func:`flat_params`)."""
        return {"target": flat_params(self.target), "momentum": None if self._bufs is None else
                [b.clone() for b in self._bufs], "optim": self.opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        target = self.ensemble.frozen_params()  # (the structure; the values are the saved ones)
        load_flat_params(target, state["target"])
        self.target = target
        self._bufs = None if state["momentum"] is None else [b.clone() for b in state["momentum"]]
        self.opt.load_state_dict(state["optim"])


def flat_params(params) -> dict:
    """``{"<layer>.<name>": tensor}``: a stacked parameter tensordict as plain tensors."""
    return {".".join(k): v.detach().clone() for k, v in params.items(True, True)}


@torch.no_grad()
def load_flat_params(params, flat: dict) -> None:
    """:func:`flat_params`'s tensors copied into ``params`` in place (whose leaves stay the same
    tensors: the ensemble's cached views of them stay valid); every key and shape must match."""
    own = {".".join(k): v for k, v in params.items(True, True)}
    if set(own) != set(flat):
        raise ValueError(f"saved parameters {sorted(flat)} do not match the network's {sorted(own)}")
    for key, value in flat.items():
        if own[key].shape != value.shape:
            raise ValueError(f"saved parameter {key} has shape {tuple(value.shape)}, the network's is "
                             f"{tuple(own[key].shape)}")
        own[key].copy_(value)
