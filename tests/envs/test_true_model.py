"""TrueModelEnv: the Goldfish gridworld's exact model as a batch-unlocked TorchRL env."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gats_rl.envs import GoldfishEnv, GoldfishLayout, TrueModelEnv


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_goldfish_true_model_env(encoding):
    layout = GoldfishLayout()
    env = TrueModelEnv.from_goldfish(layout, action_encoding=encoding)
    check_env_specs(env)
    real = GoldfishEnv(layout, batch_size=[6], action_encoding=encoding)
    td = real.rollout(30)
    model_td = env.step(td.select("observation", "position", "action").reshape(-1))
    for key in ("observation", "position", "reward", "terminated"):
        torch.testing.assert_close(model_td["next", key], td["next", key].reshape(-1, *td["next", key].shape[2:]))
