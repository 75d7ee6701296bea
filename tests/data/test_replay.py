"""Replay buffers: compact next-frame storage."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from gats_rl.data.replay import make_replay_buffer


def test_compact_frames_round_trip():
    rb = make_replay_buffer(64, 16, pixel_key="pixels")
    frames = torch.randint(0, 255, (40, 84, 84), dtype=torch.uint8)
    cur = torch.stack([frames[i : i + 4] for i in range(32)])
    nxt = torch.stack([frames[i + 1 : i + 5] for i in range(32)])
    td = TensorDict({"pixels": cur, "index_": torch.arange(32), ("next", "pixels"): nxt}, [32])
    rb.extend(td)
    stored = rb.storage[:]  # raw storage: one new frame per transition for "next"
    assert ("next", "pixels") not in stored.keys(True) and stored["next", "pixels_newest"].shape == (32, 1, 84, 84)
    batch = rb.sample()
    i = batch["index_"]
    assert torch.equal(batch["pixels"], cur[i]) and torch.equal(batch["next", "pixels"], nxt[i])
