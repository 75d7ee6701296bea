"""Specs the envs share."""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite

__all__ = ["done_spec"]


def done_spec(batch_shape=(), device=None) -> Composite:
    """TorchRL's ``done`` / ``terminated`` / ``truncated``, each bool ``[*batch_shape, 1]``."""
    batch_shape = tuple(batch_shape)
    return Composite(
        {k: Categorical(2, shape=(*batch_shape, 1), dtype=torch.bool, device=device)
         for k in ("done", "terminated", "truncated")},
        shape=batch_shape,
        device=device,
    )
