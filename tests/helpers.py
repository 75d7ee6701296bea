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


NA = 3


SMALL_G = dict(channels=(8, 8, 16, 16, 32, 32, 32))


SMALL_C = dict(channels=(8, 16, 16, 8), hidden=(32, 18))


# ------------------------------------------------------------------ synthetic game
class BallPaddle:
    """84x84 uint8 frames: walls (128) on the top and bottom 2 rows, a 6x6 ball (255)
    moving 3 px/step diagonally and bouncing off the walls and the left edge, and an
    18x4 paddle (160) at x = 78 moved by the action (0 stay, 1 up, 2 down; 4 px).

    Rewards are visible, as Atari scores are: a hit (+1) reflects the ball and flashes
    the paddle (255) in the next frame; a miss (-1) ends the episode with the ball
    gone from the next frame.
    """

    SIZE, BALL, PAD_X, PAD_H, PAD_W, WALL = 84, 6, 78, 18, 4, 2

    def __init__(self, seed=0):
        self.g = torch.Generator().manual_seed(seed)
        self.reset()

    def _randint(self, lo, hi):
        return int(torch.randint(lo, hi, (1,), generator=self.g))

    def reset(self):
        s = self
        s.x, s.y = s._randint(8, 30), s._randint(s.WALL, s.SIZE - s.WALL - s.BALL)
        s.vx, s.vy = 3, (3 if s._randint(0, 2) else -3)
        s.py = s._randint(s.WALL, s.SIZE - s.WALL - s.PAD_H)
        s.stack = [s.render()] * 4
        return torch.stack(s.stack)

    def render(self, flash=False, ball=True):
        s = self
        f = torch.zeros(s.SIZE, s.SIZE, dtype=torch.uint8)
        f[: s.WALL] = 128
        f[s.SIZE - s.WALL:] = 128
        f[s.py:s.py + s.PAD_H, s.PAD_X:s.PAD_X + s.PAD_W] = 255 if flash else 160
        if ball:
            f[s.y:s.y + s.BALL, s.x:s.x + s.BALL] = 255
        return f

    def step(self, a):
        s = self
        s.py = max(s.WALL, min(s.SIZE - s.WALL - s.PAD_H, s.py + (0, -4, 4)[a]))
        s.x, s.y = s.x + s.vx, s.y + s.vy
        lo, hi = s.WALL, s.SIZE - s.WALL - s.BALL
        if s.y < lo:
            s.y, s.vy = 2 * lo - s.y, -s.vy
        if s.y > hi:
            s.y, s.vy = 2 * hi - s.y, -s.vy
        if s.x < 0:
            s.x, s.vx = -s.x, -s.vx
        r, done = 0.0, False
        if s.vx > 0 and s.x + s.BALL > s.PAD_X:
            if s.y + s.BALL > s.py and s.y < s.py + s.PAD_H:
                s.x, s.vx, r = 2 * (s.PAD_X - s.BALL) - s.x, -s.vx, 1.0
            else:
                r, done = -1.0, True
        s.stack = s.stack[1:] + [s.render(flash=r > 0, ball=not done)]
        return torch.stack(s.stack), r, done


def train_gdm_on(loss, buffer, iterations, *, seed=0, batch=8, lr=5e-3, check_finite=False):
    """``iterations`` steps of ``loss`` (a ``GDMLoss``) with the paper's optimisers but
    generator lr ``lr``, on windows of ``buffer`` drawn with a generator seeded ``seed``;
    returns that generator (it goes on to draw held-out windows in some tests)."""
    from gats_rl.data import gdm_batch_from_sequences, sample_sequences
    from gats_rl.objectives import make_gdm_optimizers

    opt_g, opt_c = make_gdm_optimizers(loss, generator_lr=lr)
    rng = torch.Generator().manual_seed(seed)
    for _ in range(iterations):
        out = loss(gdm_batch_from_sequences(sample_sequences(buffer, batch, loss.rollout_steps, generator=rng)))
        opt_g.zero_grad()
        opt_c.zero_grad()
        (out["loss_generator"] + out["loss_critic"]).backward()
        opt_g.step()
        opt_c.step()
        if check_finite:
            assert torch.isfinite(out["loss_generator"]) and torch.isfinite(out["loss_critic"])
    return rng


def ball_centres(frames):
    """Centre (x, y) of the synthetic game's ball per frame (pixels brighter than 0.5 in
    [-1, 1], left of the paddle column, inside the walls), and whether one is drawn."""
    m = (frames[..., 2:-2, :76] > 0.5).float()
    ys = torch.arange(2, 82, dtype=torch.float32).view(-1, 1)
    xs = torch.arange(76, dtype=torch.float32).view(1, -1)
    n = m.sum((-1, -2))
    pos = torch.stack([(m * xs).sum((-1, -2)), (m * ys).sum((-1, -2))], -1) / n.clamp(min=1).unsqueeze(-1)
    return pos, n > 0


def collect(n, seed=0, policy_seed=1, keep_zero=1.0):
    """``n`` steps of one env in time order as a TorchRL-layout tensordict. A noisy
    ball-tracking policy makes hits and misses both common. ``keep_zero < 1`` keeps
    only that fraction of reward-0 transitions (for the RP's class balance)."""
    env, g = BallPaddle(seed), torch.Generator().manual_seed(policy_seed)
    obs, a, rows = env.reset(), 0, []
    for _ in range(n):
        u = float(torch.rand((), generator=g))
        if u < 0.5:
            c = env.y + env.BALL // 2 - (env.py + env.PAD_H // 2)
            a = 0 if abs(c) < 3 else (2 if c > 0 else 1)
        elif u < 0.8:
            a = int(torch.randint(0, 3, (), generator=g))
        nxt, r, done = env.step(a)
        if r != 0 or keep_zero >= 1 or float(torch.rand((), generator=g)) < keep_zero:
            rows.append((obs, a, nxt, r, done))
        obs = env.reset() if done else nxt
    p, act, nx, rew, dn = zip(*rows)
    d = torch.tensor(dn).unsqueeze(-1)
    return TensorDict(
        {"pixels": torch.stack(p), "action": torch.tensor(act),
         "next": {"pixels": torch.stack(nx), "reward": torch.tensor(rew).unsqueeze(-1), "done": d,
                  "terminated": d.clone()}},
        batch_size=[len(rows)],
    )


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
