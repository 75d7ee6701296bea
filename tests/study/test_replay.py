"""EnsembleReplay keeps members' memories apart."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from gats_rl.study.replay import EnsembleReplay


def test_ensemble_replay_keeps_members_apart():
    example = TensorDict({"x": torch.zeros(1)}, [1])
    rb = EnsembleReplay(3, capacity=5, example=example, generator=torch.Generator().manual_seed(0))
    member = torch.tensor([2, 0, 2, 2, 1, 0, 2, 2, 2])
    rb.add(member, TensorDict({"x": member.float() * 10 + torch.arange(9)}, [9]))
    assert rb.size.tolist() == [2, 1, 5]  # member 2 wrote 6 rows into a ring of 5
    sample = rb.sample(200)
    for k in range(3):
        assert torch.all((sample["x"][k] // 10) == k)
    assert set(sample["x"][2].tolist()) == {22.0, 23.0, 26.0, 27.0, 28.0}  # the oldest row (20) was overwritten


def test_a_block_of_more_rows_than_a_ring_holds_leaves_what_writes_in_order_leave():
    from gats_rl.study.replay import IndexedEnsembleReplay

    tables = (torch.arange(40), torch.zeros(40), torch.zeros(40, dtype=torch.bool))
    gen = torch.Generator().manual_seed(0)
    block = IndexedEnsembleReplay([3, 5, 20], tables, 4, gen)
    each = IndexedEnsembleReplay([3, 5, 20], tables, 4, gen)
    for c in (2, 7, 1, 11):  # (past both small rings, more than once)
        rows = torch.randint(0, 40, (3, c), generator=gen)
        block.add_blocks(torch.arange(3), rows)
        for j in range(c):
            each.add_each(rows[:, j])
    assert torch.equal(block.flat, each.flat)
    assert torch.equal(block.ptr, each.ptr) and torch.equal(block.size, each.size)
