"""A DQN run's checkpoint loads back as a policy."""

from __future__ import annotations

import pytest
import torch

from gats_rl.data.frames import collect_frames, load_frame_buffer
from gats_rl.value.dqn import load_dqn_policy

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


def test_dqn_checkpoint_loads_as_policy_and_collects(dqn_run, tmp_path):
    run, trainer = dqn_run
    q, _ = load_dqn_policy(run)
    x = torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8)
    from tensordict import TensorDict

    with torch.no_grad():
        ref = trainer.q(TensorDict({"pixels": x}, [5]))["action_value"]
        got = q(TensorDict({"pixels": x}, [5]))["action_value"]
    assert torch.allclose(ref, got)
    meta = collect_frames("Pong", 40, tmp_path / "dqn_data", policy=str(run), dqn=(q, _), eps=0.0, progress=False)
    assert meta["policy"] == str(run) and meta["frames"] == 40
    rb, _ = load_frame_buffer(tmp_path / "dqn_data")
    td = rb[torch.arange(40)]
    with torch.no_grad():
        greedy = q(TensorDict({"pixels": td["pixels"]}, [40]))["action_value"].argmax(-1)
    assert torch.equal(td["action"], greedy)  # eps = 0: every action is the DQN's
