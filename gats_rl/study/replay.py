"""Per-member replay memories for an ensemble trained as one batch."""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["EnsembleReplay", "IndexedEnsembleReplay"]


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


class IndexedEnsembleReplay:
    """Per-member replay memories of an enumerated model's transitions, stored compactly:
    a transition is its state row, action, next state row, reward and termination
    (about 10 bytes), with the observations looked up from the state table when a batch
    is drawn. Each member owns a region of one flat set of tensors, of its own capacity,
    so members that store more (Dyna-Q's generated transitions) do not make the others'
    memories larger.

    A full region is overwritten oldest first (a ring); a capacity of at least every
    transition a member will see keeps everything, as the authors' Goldfish notebook does.
    ``sample(batch)`` draws ``[K, batch]`` uniformly over each member's stored rows with
    one ``torch.rand(K, batch)`` from ``generator``. Plain tensors, not TensorDicts: at one
    transition per member per step their indexing overhead is most of the cost.
    """

    def __init__(self, capacities, num_states: int, generator: torch.Generator):
        cap = torch.as_tensor(capacities, dtype=torch.long).reshape(-1)
        if int(cap.min()) < 1:
            raise ValueError(f"every member needs a capacity >= 1, got {cap.tolist()}")
        self.K, self.capacity, self.generator = cap.numel(), cap, generator
        self.offset = torch.cumsum(cap, 0) - cap
        total = int(cap.sum())
        index_dtype = torch.int16 if num_states < 2**15 else torch.int32
        self.state = torch.zeros(total, dtype=index_dtype)
        self.next_state = torch.zeros(total, dtype=index_dtype)
        self.action = torch.zeros(total, dtype=torch.uint8)
        self.reward = torch.zeros(total, dtype=torch.float32)
        self.terminated = torch.zeros(total, dtype=torch.bool)
        self.ptr = torch.zeros(self.K, dtype=torch.long)
        self.size = torch.zeros(self.K, dtype=torch.long)

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.state, self.next_state, self.action, self.reward,
                                                          self.terminated))

    def _write(self, slot, state, action, next_state, reward, terminated):
        self.state[slot] = state.to(self.state.dtype)
        self.next_state[slot] = next_state.to(self.state.dtype)
        self.action[slot] = action.to(torch.uint8)
        self.reward[slot] = reward.to(torch.float32)
        self.terminated[slot] = terminated.to(torch.bool)

    def add_each(self, state, action, next_state, reward, terminated) -> None:
        """One transition per member, member ``k``'s at row ``k`` of each ``[K]`` tensor."""
        self._write(self.offset + self.ptr, state, action, next_state, reward, terminated)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = torch.clamp(self.size + 1, max=self.capacity)

    def add(self, member, state, action, next_state, reward, terminated) -> None:
        """Any number of transitions, row ``i`` to member ``member[i]``."""
        member = member.reshape(-1)
        if member.numel() == 0:
            return
        order = torch.argsort(member, stable=True)
        member = member[order]
        counts = torch.bincount(member, minlength=self.K)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(member.numel()) - starts[member]
        slot = self.offset[member] + (self.ptr[member] + rank) % self.capacity[member]
        self._write(slot, state[order], action[order], next_state[order], reward[order], terminated[order])
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = torch.minimum(self.size + counts, self.capacity)

    def sample(self, batch: int):
        """``(state, action, next_state, reward, terminated)``, each ``[K, batch]`` (rows and
        actions as int64)."""
        u = torch.rand(self.K, batch, generator=self.generator)
        idx = (u * self.size.unsqueeze(-1)).long() + self.offset.unsqueeze(-1)
        return (self.state[idx].long(), self.action[idx].long(), self.next_state[idx].long(), self.reward[idx],
                self.terminated[idx])
