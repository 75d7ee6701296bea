"""Per-member replay memories for an ensemble trained as one batch."""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["EnsembleReplay"]


class EnsembleReplay:
    """``K`` ring buffers in one set of tensors ``[K, capacity, ...]``.

    ``add(member, data)`` appends rows to their members' rings (any number per
    member, vectorised); ``sample(batch)`` draws ``[K, batch]`` with independent
    uniform indices per member. Hand-written because TorchRL's buffers sample over the
    whole storage, and the study needs ``K`` independent memories sampled in one gather.
    """

    def __init__(self, num_members: int, capacity: int, example: TensorDict, generator: torch.Generator):
        self.K, self.capacity, self.generator = num_members, capacity, generator
        self.data = example[:1].expand(num_members, capacity).clone().zero_()
        self.ptr = torch.zeros(num_members, dtype=torch.long)
        self.size = torch.zeros(num_members, dtype=torch.long)

    def add(self, member: torch.Tensor, rows: TensorDict) -> None:
        member = member.reshape(-1)
        if member.numel() == 0:
            return
        order = torch.argsort(member, stable=True)
        member, rows = member[order], rows[order]
        counts = torch.bincount(member, minlength=self.K)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(member.numel()) - starts[member]
        slot = (self.ptr[member] + rank) % self.capacity
        self.data[member, slot] = rows
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = torch.clamp(self.size + counts, max=self.capacity)

    def sample(self, batch: int) -> TensorDict:
        u = torch.rand(self.K, batch, generator=self.generator)
        idx = (u * self.size.unsqueeze(-1)).long()
        return self.data[torch.arange(self.K).unsqueeze(-1), idx]
