"""Frames collected to disk for the world model."""

from __future__ import annotations

import pytest
import torch

from gats_rl.data.frames import load_frame_buffer
from gats_rl.data.samplers import sample_sequences
from tests.helpers import (
    TEST_FRAMES,
    TRAIN_FRAMES,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------- collect
def test_collect_writes_time_ordered_buffer_with_episode_ends(data):
    rb, meta = load_frame_buffer(data["train"])
    assert meta == data["meta"]
    assert {k: meta[k] for k in ("game", "mode", "difficulty", "frames", "policy", "seed")} == {
        "game": "Pong", "mode": None, "difficulty": None, "frames": TRAIN_FRAMES, "policy": "random", "seed": 1}
    assert len(rb) == TRAIN_FRAMES
    td = rb[torch.arange(TRAIN_FRAMES)]
    assert td["pixels"].shape == (TRAIN_FRAMES, 4, 84, 84) and td["pixels"].dtype == torch.uint8
    assert td["next", "pixels"].shape == (TRAIN_FRAMES, 4, 84, 84)  # rebuilt by CompactNextFrames
    assert int(td["action"].min()) >= 0 and int(td["action"].max()) < meta["num_actions"] == 6
    done = td["next", "done"].reshape(-1)
    ends = torch.nonzero(done).reshape(-1)
    # Truncated at 400 emulator frames, of which up to 30 went to no-op starts.
    assert len(ends) == meta["episodes"] == 3
    assert (torch.diff(ends, prepend=ends.new_tensor([-1])) <= 100).all() and (ends >= 90).all()
    # Time order: each step's state is the previous step's next state, except after a reset.
    same = (td["pixels"][1:] == td["next", "pixels"][:-1]).flatten(1).all(1)
    assert same[~done[:-1]].all() and not same[done[:-1]].any()

    test_rb, test_meta = load_frame_buffer(data["test"])
    assert len(test_rb) == TEST_FRAMES and test_meta["seed"] == 2


def test_sampled_sequences_stay_inside_episodes(data):
    rb, _ = load_frame_buffer(data["train"])
    seqs = sample_sequences(rb, 256, 4, generator=torch.Generator().manual_seed(0))
    done = seqs["next", "done"].squeeze(-1)
    assert not done[:, :-1].any()  # a done may only close a window
    assert (seqs["pixels"][:, 1:] == seqs["next", "pixels"][:, :-1]).all()
    starts = seqs["collector", "traj_ids"][:, 0]
    assert (seqs["collector", "traj_ids"] == starts[:, None]).all()
