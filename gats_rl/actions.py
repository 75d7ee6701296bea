"""Discrete actions in a spec's encoding, through the spec's own conversions.

Shared by the envs, the planners and the models, so each reads and writes an action the
way its action spec (``OneHot`` or ``Categorical``) says, without writing the conversion
again.
"""

from __future__ import annotations

import torch
from torchrl.data import Categorical, OneHot, TensorSpec

__all__ = ["encode_actions", "decode_actions", "num_actions_of"]


def encode_actions(index: torch.Tensor, spec: TensorSpec) -> torch.Tensor:
    """Action indices ``[N]`` in the encoding of ``spec`` (one-hot or categorical, no batch
    dims), through the spec's own conversion (``Categorical.to_one_hot``)."""
    if isinstance(spec, OneHot):
        return spec.to_categorical_spec().to_one_hot(index).to(spec.dtype)
    if isinstance(spec, Categorical) and spec.shape in (torch.Size([]), torch.Size([1])):
        return index.to(spec.dtype).reshape(*index.shape, *spec.shape)
    raise ValueError(
        f"the planner enumerates a single discrete action: it needs a OneHot or Categorical action spec of "
        f"shape () or (1,), got {type(spec).__name__} of shape {tuple(spec.shape)}"
    )


def decode_actions(action: torch.Tensor, spec: TensorSpec) -> torch.Tensor:
    """The categorical index of ``action`` in the encoding of ``spec`` (``OneHot.to_categorical``)."""
    if isinstance(spec, OneHot):
        return spec.to_categorical(action)
    if spec.shape == torch.Size([1]):
        return action.squeeze(-1).long()
    return action.long()


def num_actions_of(spec: TensorSpec) -> int:
    """The number of actions of a discrete (``OneHot`` or ``Categorical``) spec."""
    if isinstance(spec, (OneHot, Categorical)):
        return int(spec.space.n)
    raise ValueError(f"the planner needs a discrete (OneHot or Categorical) action spec, got {type(spec).__name__}")
