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
        members: instead of the two above, the ``K`` member modules themselves.
    """

    def __init__(self, make_member: Callable[[], nn.Module] | None, seeds=None, *, members=None):
        super().__init__()
        if members is None:
            members = []
            for seed in seeds:
                torch.manual_seed(int(seed))
                members.append(make_member())
        members = list(members)
        self.num_members = len(members)
        self.params = TensorDict.from_modules(*members, as_module=True)
        # A parameter-free copy to call functionally; the stacked params are the only state.
        base = copy.deepcopy(members[0])
        self.__dict__["_base"] = base.to("meta")
        self._mlp_layers = None
        if isinstance(base, nn.Sequential):
            layers = []
            for name, layer in base.named_children():
                if isinstance(layer, nn.Linear):
                    layers.append((name, None))
                elif not any(True for _ in layer.parameters()) and not any(True for _ in layer.buffers()):
                    layers.append((None, layer))
                else:
                    layers = None
                    break
            if layers is not None:
                self._mlp_layers = [(n, lay) for n, lay in layers]

    def _call(self, params, x):
        with params.to_module(self._base):
            return self._base(x)

    def forward(self, x: torch.Tensor, params: TensorDictBase | None = None) -> torch.Tensor:
        params = self.params if params is None else params
        if self._mlp_layers is not None and x.dim() == 3:
            return self._mlp_stacked(x, params)
        return torch.vmap(self._call)(params, x)

    def all_members(self, x: torch.Tensor, params: TensorDictBase | None = None) -> torch.Tensor:
        params = self.params if params is None else params
        if self._mlp_layers is not None and x.dim() == 2:
            return self._mlp_stacked(x.expand(self.num_members, *x.shape), params)
        return torch.vmap(self._call, in_dims=(0, None))(params, x)

    def mlp_leaves(self, params: TensorDictBase | None = None) -> list | None:
        """For a Sequential of Linear layers and parameter-free activations: per layer,
        ``(weight [K, out, in], bias [K, out] or None)`` for a Linear and ``layer`` for an
        activation, read from ``params`` (default the ensemble's own). Cached per params object:
        its tensors are updated in place, so the list stays valid, but a leaf *replaced* in
        ``params`` after the first call is not seen. ``None`` for other networks."""
        if self._mlp_layers is None:
            return None
        params = self.params if params is None else params
        # (A tensordict lookup costs ~15 us: read once per params object, not per layer per
        # call; one slot for the ensemble's own and one for the last other, e.g. a target.)
        slot = "_own_leaves" if params is self.params else "_other_leaves"
        cached = self.__dict__.get(slot)
        if cached is not None and cached[0] is params:
            return cached[1]
        leaves = [layer if name is None else (params.get((name, "weight")), params.get((name, "bias"), None))
                  for name, layer in self._mlp_layers]
        self.__dict__[slot] = (params, leaves)
        return leaves

    def _mlp_stacked(self, x, params, leaves=None):
        # [K, N, in] through each member's layers with one batched matmul per layer:
        # a third of vmap's time for the study's 2-50-4 MLP (forward and backward).
        h = x
        for layer in leaves or self.mlp_leaves(params):
            if not isinstance(layer, tuple):
                h = layer(h)
                continue
            weight, bias = layer  # [K, out, in], [K, out]
            if bias is None:
                h = torch.bmm(h, weight.transpose(1, 2))
            else:
                h = torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2))
        return h

    def per_sample(self, x: torch.Tensor, member: torch.Tensor, params: TensorDictBase | None = None) -> torch.Tensor:
        """Sample ``i`` of ``x`` ``[N, ...]`` through member ``member[i]``: the members'
        parameters are gathered per sample and vmapped over, so each sample costs one
        member's arithmetic (not ``K``)."""
        params = self.params if params is None else params
        if self._mlp_layers is not None:
            return self._mlp_per_sample(x, member, params)
        p = params[member]
        return torch.vmap(self._call)(p, x.unsqueeze(1)).squeeze(1)

    def _mlp_per_sample(self, x, member, params):
        # A Sequential of Linear layers and parameter-free activations, done with one
        # gathered matmul per layer: vmap's fixed cost is ~10x the arithmetic of a
        # 2-50-4 MLP on a few hundred tree nodes.
        h = x
        for name, layer in self._mlp_layers:
            if name is None:
                h = layer(h)
                continue
            weight = params.get((name, "weight"))[member]  # [N, out, in]
            h = torch.bmm(weight, h.unsqueeze(-1)).squeeze(-1)
            bias = params.get((name, "bias"), None)
            if bias is not None:
                h = h + bias[member]
        return h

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

    Each node goes through its own member only (:meth:`StackedEnsemble.per_sample`).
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
        values = self.ensemble.per_sample(obs.reshape(-1, obs.shape[-1]), member, self.params)
        tensordict.set(self.out_key, values.reshape(*obs.shape[:-1], -1))
        return tensordict
