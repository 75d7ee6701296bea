"""Helpers the losses share."""

from tensordict.nn import TensorDictModule
from torch import nn


def unwrap_network(module: nn.Module) -> nn.Module:
    """The plain network inside a ``TensorDictModule`` (the losses call networks on
    tensors because they feed them reshaped, concatenated batches)."""
    return module.module if isinstance(module, TensorDictModule) else module
