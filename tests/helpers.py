"""Shared test helpers: a user-written table MDP model env, a synthetic ball-and-paddle game,
and the reduced network widths the world-model tests train at."""

from __future__ import annotations

import itertools

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import (
    Categorical,
    Composite,
    OneHot,
    Unbounded,
)
from torchrl.envs.model_based import ModelBasedEnvBase

from gats_rl.config import load_config


class TableModelEnv(ModelBasedEnvBase):
    """A user-written model env: a random deterministic finite MDP given by tables.

    State key "state" (int64 [1]); reads "action" (categorical or one-hot)."""

    def __init__(self, next_state, reward, terminal, one_hot=False):
        super().__init__(torch.nn.Identity(), batch_size=torch.Size([]))
        self.next_state, self.reward_table, self.terminal = next_state, reward, terminal
        n_states, n_actions = next_state.shape
        self.observation_spec = Composite(state=Categorical(n_states, shape=(1,), dtype=torch.int64))
        self.action_spec = OneHot(n_actions) if one_hot else Categorical(n_actions)
        self.reward_spec = Unbounded(shape=(1,))
        self.one_hot = one_hot

    def _reset(self, tensordict=None, **kwargs):
        shape = tensordict.batch_size if tensordict is not None else torch.Size([])
        state = tensordict.get("state") if tensordict is not None and "state" in tensordict.keys() else torch.zeros(*shape, 1, dtype=torch.int64)
        return TensorDict({"state": state.clone(), "done": torch.zeros(*shape, 1, dtype=torch.bool)}, shape)

    def _step(self, tensordict):
        s = tensordict.get("state").squeeze(-1)
        a = tensordict.get("action")
        a = a.to(torch.uint8).argmax(-1) if self.one_hot else a
        shape = tensordict.batch_size
        return TensorDict(
            {"state": self.next_state[s, a].unsqueeze(-1), "reward": self.reward_table[s, a].unsqueeze(-1),
             "done": self.terminal[s, a].unsqueeze(-1)},
            shape,
        )


def random_mdp(n_states, n_actions, seed, p_terminal=0.15):
    g = torch.Generator().manual_seed(seed)
    nxt = torch.randint(n_states, (n_states, n_actions), generator=g)
    rew = torch.randn(n_states, n_actions, generator=g)
    term = torch.rand(n_states, n_actions, generator=g) < p_terminal
    q = torch.randn(n_states, n_actions, generator=g)
    return nxt, rew, term, q


def q_module(q_table):
    return TensorDictModule(lambda s: q_table[s.squeeze(-1)], in_keys=["state"], out_keys=["action_value"])


def brute_force_xi(s0, nxt, rew, term, q, depth, gamma):
    n_actions = nxt.shape[1]
    if depth == 0:
        return q[s0].clone()
    best = torch.full((n_actions,), -float("inf"), dtype=torch.float64)
    for seq in itertools.product(range(n_actions), repeat=depth):
        s, ret, ended = s0, 0.0, False
        for h, a in enumerate(seq):
            ret += gamma**h * float(rew[s, a])
            if bool(term[s, a]):
                ended = True
                break
            s = int(nxt[s, a])
        if not ended:
            ret += gamma**depth * float(q[s].max())
        best[seq[0]] = max(best[seq[0]], ret)
    return best.float()


# The synthetic ball-and-paddle game and the tiny GDM widths live in the package (the
# benchmarks use them too).
from gats_rl.testing import NA, SMALL_C, SMALL_G, BallPaddle, ball_centres, collect, train_gdm_on  # noqa: E402,F401


def _frames(b, dtype=torch.uint8):
    return torch.randint(0, 256, (b, 4, 84, 84), dtype=dtype)


# ---------------------------------------------------------------------- GDM loss
def _seq_batch(b=4, k=3, one_hot=False):
    a = torch.randint(0, NA, (b, k))
    if one_hot:
        a = torch.nn.functional.one_hot(a, NA).bool()
    return TensorDict({"pixels_seq": torch.randint(0, 256, (b, 4 + k, 84, 84), dtype=torch.uint8),
                       "action_seq": a}, [b])


# A reduced GDM (the full one costs ~10 s per update here).
#: The Goldfish layout of the DQN and GATS loop tests: 5 x 5, bucket in the top-right corner.
SMALL_GOLDFISH = ["env.goldfish.width=5", "env.goldfish.height=5", "env.goldfish.bucket=[4,0]"]

#: A GATS-loop world model (``gats_pong*`` presets) at test widths.
SMALL_GDM = ["world_model.model.generator_channels=[8,8,16,16,32,32,32]", "world_model.model.critic_channels=[8,16,16,8]",
             "world_model.model.critic_hidden=[32,18]", "world_model.model.rp_num_cells=[8,8,8]", "world_model.model.rp_hidden=[32]",
             "world_model.model.noise_dim=8", "world_model.batch_size=4"]


#: ``gats-rl gdm train`` (preset ``gdm_pong``) at test widths, logging and checkpointing every 2 iterations.
GDM_TRAIN_SMALL = [
    "world_model.model.generator_channels=[8,8,16,16,32,32,32]", "world_model.model.critic_channels=[8,16,16,8]",
    "world_model.model.critic_hidden=[32,18]", "world_model.model.rp_num_cells=[8,8,8]", "world_model.model.rp_hidden=[16]",
    "world_model.batch_size=8", "logger.log_interval=2", "logger.image_interval=2", "logger.test_sequences=4",
    "logger.image_sequences=2", "logger.progress=false", "checkpoint.every_iterations=2",
]


def gdm_train_cfg(*extra):
    """The preset ``gdm_pong`` at test widths (:data:`GDM_TRAIN_SMALL`) plus ``extra`` overrides."""
    return load_config("gdm_pong", [*GDM_TRAIN_SMALL, *extra])


#: Frames of the collected Pong data the world-model tests train and test on.
TRAIN_FRAMES, TEST_FRAMES = 300, 200


def make_member():
    return nn.Sequential(nn.Linear(2, 50), nn.ReLU(), nn.Linear(50, 4))


class CoresProbe(TensorDictModuleBase):
    """A last policy stage that writes ``"worker_cores"`` (int64 ``[*B, 1]``): the bit mask
    of the cores the acting thread may run on, as a collector worker saw it."""

    in_keys: list = []
    out_keys = ["worker_cores"]

    def forward(self, tensordict):
        import os

        mask = sum(1 << c for c in os.sched_getaffinity(0))
        tensordict.set("worker_cores", torch.full((*tensordict.batch_size, 1), mask, dtype=torch.int64))
        return tensordict
