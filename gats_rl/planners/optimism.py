"""Wasserstein optimism: the paper's exploration bonus from the GDM critic.

The paper observes that the critic's Wasserstein estimate is high for rarely
visited state-action pairs and uses it as a pseudo-count ``Ñ(x, a)``. The
optimistic value is ``Q̃ = Q + C`` with

    C(x, a) = c * sqrt(1 / Ñ(x, a)) + gamma * E[C(x', pi(x'))],

learned by a second DQN on the bonus reward, and actions come from planning on
``Xi + C`` instead of epsilon-greedy. The paper does not give the map from the
Wasserstein estimate ``W`` to ``Ñ``; here

    W(x, a) = D(x, a, x') - D(x, a, G(x, a))        (real minus generated next frame)
    Ñ(x, a) = max(w_scale / max(W, eps), 1) ** 2     (W >= w_scale counts as one visit)

so the bonus ``c * sqrt(1/Ñ) = c * min(max(W, eps) / w_scale, 1)`` grows with the
critic's estimate and is at most ``c``. ``w_scale`` sets where it saturates.

* :class:`WassersteinBonus` computes ``W``, ``Ñ`` and the bonus on real transitions.
* :func:`bonus_transitions` swaps the reward of a batch for the bonus, so TorchRL's
  ``DQNLoss`` trains ``C`` "the same way we learn Q".
* :class:`OptimisticAction`, a policy stage after the planner, acts by
  ``argmax_a Xi(x, a) + C(x, a)``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["WassersteinBonus", "bonus_transitions", "OptimisticAction"]


class WassersteinBonus(TensorDictModuleBase):
    """Reads a real transition (``pixels_key``, ``"action"``, ``("next", pixels_key)``);
    writes ``"wasserstein"`` ``[B, 1]``, ``"pseudo_count"`` ``[B, 1]`` and ``bonus_key`` ``[B, 1]``.

    Args:
        generator: writes ``next_frame_key`` from (``pixels_key``, ``"action"``).
        critic: writes ``critic_key`` from (``pixels_key``, ``next_frame_key``, ``"action"``).
        c: bonus scale (the paper's ``c``).
        w_scale: the ``W`` at which the bonus saturates at ``c``.
    """

    def __init__(self, generator, critic, *, c: float = 1.0, w_scale: float = 1.0, eps: float = 1e-6,
                 pixels_key="pixels", next_frame_key="next_frame", critic_key="critic_score", bonus_key="bonus"):
        super().__init__()
        self.generator, self.critic = generator, critic
        self.c, self.w_scale, self.eps = float(c), float(w_scale), float(eps)
        self.pixels_key, self.next_frame_key, self.critic_key, self.bonus_key = pixels_key, next_frame_key, critic_key, bonus_key
        self.in_keys = [pixels_key, "action", ("next", pixels_key)]
        self.out_keys = ["wasserstein", "pseudo_count", bonus_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = tensordict.select(self.pixels_key, "action").copy()
        real_next = tensordict.get(("next", self.pixels_key))[..., -1, :, :]
        real_next = real_next.to(torch.float32) / 127.5 - 1 if real_next.dtype == torch.uint8 else real_next
        fake = self.generator(base.copy()).get(self.next_frame_key)
        d_real = self.critic(base.copy().set(self.next_frame_key, real_next)).get(self.critic_key)
        d_fake = self.critic(base.copy().set(self.next_frame_key, fake)).get(self.critic_key)
        w = (d_real - d_fake).reshape(*tensordict.batch_size, 1)
        count = (self.w_scale / w.clamp(min=self.eps)).clamp(min=1.0) ** 2
        tensordict.set("wasserstein", w)
        tensordict.set("pseudo_count", count)
        tensordict.set(self.bonus_key, self.c * count.rsqrt())
        return tensordict


def bonus_transitions(batch: TensorDictBase, bonus: torch.Tensor, reward_key=("next", "reward")) -> TensorDictBase:
    """A shallow copy of ``batch`` whose reward is ``bonus``: feed it to a ``DQNLoss`` over ``C``."""
    out = batch.copy()
    out.set(reward_key, bonus.reshape(out.get(reward_key).shape).to(out.get(reward_key).dtype))
    return out


class OptimisticAction(TensorDictModuleBase):
    """Acts by ``argmax_a [Xi(x, a) + C(x, a)]``: a policy stage after the planner.

    Reads ``plan_value_key`` (the planner's ``Xi``, ``[B, A]``) and what
    ``bonus_module`` reads (a Q-style network over the same state writing
    ``bonus_value_key`` ``[B, A]``); writes ``optimistic_value_key`` (their sum) and
    ``action_key`` (its argmax in ``action_spec``'s encoding). Use it instead of
    epsilon-greedy, as the paper does. :meth:`after` takes the keys and the action
    spec from a :class:`~gats_rl.planners.TreeSearchPolicy`.
    """

    def __init__(self, bonus_module: TensorDictModuleBase, action_spec, *, plan_value_key="plan_value",
                 bonus_value_key="action_value", optimistic_value_key="optimistic_value", action_key="action"):
        super().__init__()
        self.bonus_module, self.action_spec = bonus_module, action_spec
        self.plan_value_key, self.bonus_value_key = plan_value_key, bonus_value_key
        self.optimistic_value_key, self.action_key = optimistic_value_key, action_key
        self.in_keys = [plan_value_key, *[k for k in bonus_module.in_keys if k != plan_value_key]]
        self.out_keys = [optimistic_value_key, action_key]

    @classmethod
    def after(cls, planner, bonus_module: TensorDictModuleBase, **kwargs) -> OptimisticAction:
        k = planner.tensor_keys
        return cls(bonus_module, planner.action_spec, plan_value_key=k.plan_value, action_key=k.action, **kwargs)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from gats_rl.planners.search import encode_actions

        states = tensordict.select(*self.bonus_module.in_keys).copy()
        bonus = self.bonus_module(states).get(self.bonus_value_key)
        total = tensordict.get(self.plan_value_key) + bonus
        tensordict.set(self.optimistic_value_key, total)
        spec = self.action_spec
        action = encode_actions(total.argmax(-1).reshape(-1), spec).reshape(*tensordict.batch_size, *spec.shape)
        tensordict.set(self.action_key, action)
        return tensordict
