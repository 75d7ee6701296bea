"""Reading Pong's ball and paddles from the 84x84 frames, and a scripted policy that
tracks the ball.

The rule, read from frames of :func:`~gats_rl.envs.make_atari_env` ("Pong": ALE's
grey-scale 84x84 resize; checked on random play): the background is grey level 87; the
score sits in rows 0-8, the walls in rows 9-13 and 77-83 (236, white), so the field is
rows 14-76. The agent's paddle (right, 147) fills columns 73-75, the computer's (left,
148) columns 8-10; the ball (236, blurred by the resize to a 2x2 patch peaking near 224)
is the only thing brighter than 130 between them (columns 11-72). So:

* ball: pixels > 130 in rows 14-76, columns 11-72; its centre is their mean weighted by
  ``level - 87``. Not seen when none is that bright (between points, or over a paddle);
* paddles: pixels differing from the background by more than 30 in rows 14-76 of their
  columns; the centre row of those.

Generated frames (float in [-1, 1]) are read on the same 0-255 scale.

Written here: no library reads Atari objects from frames; TorchRL's Atari tools stop
at the preprocessing. ALE's RAM holds the positions too, but a generated frame has no
RAM, and the point is to measure what the GDM draws.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["read_pong", "PongTracker", "FIELD_ROWS", "BALL_COLUMNS", "AGENT_PADDLE_COLUMNS", "CPU_PADDLE_COLUMNS"]

BACKGROUND = 87
FIELD_ROWS = (14, 77)            # [start, stop)
BALL_COLUMNS = (11, 73)
AGENT_PADDLE_COLUMNS = (73, 76)
CPU_PADDLE_COLUMNS = (8, 11)
BALL_LEVEL = 130
PADDLE_CONTRAST = 30


def _levels(frames: torch.Tensor) -> torch.Tensor:
    if frames.dtype == torch.uint8:
        return frames.float()
    return (frames.float().clamp(-1, 1) + 1) * 127.5


def read_pong(frames: torch.Tensor) -> dict:
    """Positions in Pong frames ``[*B, 84, 84]`` (uint8, or float in [-1, 1]).

    Returns ``ball`` (``[*B, 2]``: x, y in pixels), ``ball_seen`` (bool ``[*B]``),
    ``paddle`` and ``cpu_paddle`` (``[*B]``: the centre row) with ``paddle_seen`` and
    ``cpu_paddle_seen``, and ``paddle_height`` / ``cpu_paddle_height`` (``[*B]``: the
    rows each covers, 0 when unseen). Unseen positions are NaN."""
    if frames.shape[-2:] != (84, 84):
        raise ValueError(f"read_pong reads 84x84 frames, got shape {tuple(frames.shape)}")
    lv = _levels(frames)
    r0, r1 = FIELD_ROWS
    rows = torch.arange(r0, r1, dtype=torch.float32, device=lv.device)
    out = {}
    c0, c1 = BALL_COLUMNS
    field = lv[..., r0:r1, c0:c1]
    weight = torch.where(field > BALL_LEVEL, field - BACKGROUND, torch.zeros_like(field))
    mass = weight.sum((-1, -2))
    cols = torch.arange(c0, c1, dtype=torch.float32, device=lv.device)
    seen = mass > 0
    x = (weight * cols).sum((-1, -2)) / mass.clamp(min=1e-6)
    y = (weight * rows.unsqueeze(-1)).sum((-1, -2)) / mass.clamp(min=1e-6)
    nan = torch.full_like(x, float("nan"))
    out["ball"] = torch.stack([torch.where(seen, x, nan), torch.where(seen, y, nan)], -1)
    out["ball_seen"] = seen
    for name, (p0, p1) in (("paddle", AGENT_PADDLE_COLUMNS), ("cpu_paddle", CPU_PADDLE_COLUMNS)):
        band = lv[..., r0:r1, p0:p1]
        hit = ((band - BACKGROUND).abs() > PADDLE_CONTRAST).any(-1).float()  # [*B, rows]
        n = hit.sum(-1)
        centre = (hit * rows).sum(-1) / n.clamp(min=1)
        out[name] = torch.where(n > 0, centre, torch.full_like(centre, float("nan")))
        out[f"{name}_seen"] = n > 0
        out[f"{name}_height"] = n  # rows it covers (difficulty 1 halves the computer's: about 7 -> 3-4)
    return out


class PongTracker(TensorDictModuleBase):
    """A scripted Pong policy: moves its paddle toward the ball, read from the last frame
    of ``pixels_key`` by :func:`read_pong`, with probability ``eps`` of a random action.

    Reads ``pixels_key`` (uint8 ``[*B, F, 84, 84]``); writes ``action_key`` (int64 ``[*B]``
    in the env's minimal action set). ``up``/``down``/``stay``: the action indices that
    move the agent's paddle (Pong's minimal set ``NOOP, FIRE, RIGHT, LEFT, ...``: RIGHT
    moves it up). ``dead_zone``: rows of slack before it moves. It scores and concedes
    both, which a random agent almost never does (about 9 points in 10,000 frames), so
    data it collects holds reward events of each sign for the reward predictor."""

    def __init__(self, num_actions: int, *, eps: float = 0.1, up: int = 2, down: int = 3, stay: int = 0,
                 dead_zone: float = 2.0, seed: int = 0, pixels_key="pixels", action_key="action"):
        super().__init__()
        if not 0 <= eps <= 1:
            raise ValueError(f"eps must be in [0, 1], got {eps}")
        if max(up, down, stay) >= num_actions:
            raise ValueError(f"actions up={up}, down={down}, stay={stay} must be < num_actions={num_actions}")
        self.num_actions, self.eps, self.dead_zone = int(num_actions), float(eps), float(dead_zone)
        self.up, self.down, self.stay = int(up), int(down), int(stay)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.pixels_key, self.action_key = pixels_key, action_key
        self.in_keys, self.out_keys = [pixels_key], [action_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frame = tensordict.get(self.pixels_key)[..., -1, :, :]
        seen = read_pong(frame)
        gap = seen["ball"][..., 1] - seen["paddle"]  # > 0: the ball is below the paddle's centre
        action = torch.full(gap.shape, self.stay, dtype=torch.long)
        action = torch.where(gap < -self.dead_zone, self.up, action)
        action = torch.where(gap > self.dead_zone, self.down, action)  # NaN gaps (no ball) stay
        explore = torch.rand(gap.shape, generator=self.gen) < self.eps
        action = torch.where(explore, torch.randint(self.num_actions, gap.shape, generator=self.gen), action)
        tensordict.set(self.action_key, action.to(frame.device))
        return tensordict
