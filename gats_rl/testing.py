"""Small synthetic workloads that the test suite and the benchmarks share: a
ball-and-paddle game with visible rewards (:class:`BallPaddle`, :func:`collect`,
:func:`ball_centres`), the reduced GDM widths the world-model tests train at
(``SMALL_G``, ``SMALL_C``) and a bare GDM training loop (:func:`train_gdm_on`). Like
``torch.testing``: part of the package so that ``benchmarks/`` need not import the tests.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["NA", "SMALL_G", "SMALL_C", "BallPaddle", "train_gdm_on", "ball_centres", "collect"]

#: The synthetic game's actions: stay, up, down.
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
        if check_finite and not (torch.isfinite(out["loss_generator"]) and torch.isfinite(out["loss_critic"])):
            raise FloatingPointError(f"GDM losses not finite: {float(out['loss_generator'])}, "
                                     f"{float(out['loss_critic'])}")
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
