"""Independent networks trained side by side as one batched ensemble.

``K`` copies of a network (one per seed) have their parameters stacked with
``TensorDict.from_modules`` and are called with ``torch.vmap``, so one forward or
backward runs all members. With an elementwise optimiser (SGD, momentum, Adam) a
step on the sum of the members' losses is exactly one independent step per member:
member ``k``'s gradient only depends on member ``k``'s loss.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["StackedEnsemble", "EnsembleQValues"]


class StackedEnsemble(nn.Module):
    """``K`` members of one architecture with stacked parameters.

    ``forward(x)`` takes ``x`` of shape ``[K, N, ...]`` (member ``k`` sees ``x[k]``)
    and returns ``[K, N, ...]``; :meth:`all_members` evaluates every member on the
    same ``[N, ...]`` input (``[K, N, ...]`` out).

    Args:
        make_member: builds one member (called ``K`` times, under ``torch.manual_seed(seed)``).
        seeds: one seed per member.
    """

    def __init__(self, make_member: Callable[[], nn.Module], seeds):
        super().__init__()
        members = []
        for seed in seeds:
            torch.manual_seed(int(seed))
            members.append(make_member())
        self.num_members = len(members)
        self.params = TensorDict.from_modules(*members, as_module=True)
        # A parameter-free copy to call functionally; the stacked params are the only state.
        base = copy.deepcopy(members[0])
        self.__dict__["_base"] = base.to("meta")

    def _call(self, params, x):
        with params.to_module(self._base):
            return self._base(x)

    def forward(self, x: torch.Tensor, params: TensorDictBase | None = None) -> torch.Tensor:
        return torch.vmap(self._call)(self.params if params is None else params, x)

    def all_members(self, x: torch.Tensor, params: TensorDictBase | None = None) -> torch.Tensor:
        return torch.vmap(self._call, in_dims=(0, None))(self.params if params is None else params, x)

    def member(self, k: int) -> nn.Module:
        """A standalone copy of member ``k`` (for checks and export)."""
        net = copy.deepcopy(self._base).to_empty(device=self.params.device)
        self.params[k].detach().clone().to_module(net)
        return net

    def frozen_params(self) -> TensorDictBase:
        """A detached copy of the stacked parameters (a target network)."""
        return self.params.detach().clone()


class EnsembleQValues(TensorDictModuleBase):
    """Q values of each node by its own member: reads ``obs_key`` ``[N, F]`` and
    ``member_key`` ``[N]`` or ``[N, 1]`` (int64), writes ``out_key`` ``[N, A]``.

    Evaluates every member on every node and gathers (``K`` times the arithmetic of
    the right member only, which for small Q networks is cheaper than grouping).
    ``params`` overrides the ensemble's own (e.g. a target copy)."""

    def __init__(self, ensemble: StackedEnsemble, *, obs_key="observation", member_key="member",
                 out_key="action_value", params: TensorDictBase | None = None):
        super().__init__()
        self.ensemble, self.params = ensemble, params
        self.obs_key, self.member_key, self.out_key = obs_key, member_key, out_key
        self.in_keys, self.out_keys = [obs_key, member_key], [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key)
        member = tensordict.get(self.member_key).reshape(-1)
        values = self.ensemble.all_members(obs.reshape(-1, obs.shape[-1]), self.params)  # [K, N, A]
        picked = values[member, torch.arange(member.numel(), device=member.device)]
        tensordict.set(self.out_key, picked.reshape(*obs.shape[:-1], -1))
        return tensordict
