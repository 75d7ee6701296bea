"""The paper's "Goldfish and gold bucket" gridworld as a batched, torch-native TorchRL env.

Coordinates are ``(x, y)`` with ``x`` the column and ``y`` the row, ``y`` growing
downwards (the paper's figure draws the sharks at the bottom and says the fish
"learns the down action is not a good action"). Moves that would leave the grid
keep the fish where it is (walls).

The default layout is the one of the authors' public notebook: a 10x10 grid, the
fish starts at (0, 0), the gold bucket is at (9, 0) and every cell of the row
``y = 9`` holds a shark. Reaching the bucket gives +1 and ends the episode, a shark
gives -1 and ends it, every other step costs 0.05, and an episode is truncated
after 100 steps. See ``docs/goldfish.md`` for a picture.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from gats_rl.conversions import decode_actions
from gats_rl.envs.specs import done_spec

__all__ = ["GoldfishLayout", "GoldfishEnv", "ACTION_NAMES", "ACTION_DELTAS", "MOVES", "NOTEBOOK_ACTION_ORDER",
           "OBSERVATIONS", "REWARD_TIMINGS"]

#: ``GoldfishEnv(observation=...)``: ``"unit"`` scales the position to [0, 1]; ``"raw"``
#: feeds the integer coordinates as floats (the authors' notebook).
OBSERVATIONS = ("unit", "raw")
#: ``GoldfishLayout(reward_on=...)``: ``"arrival"`` pays a cell's reward on the move into
#: it and ends the episode there; ``"departure"`` pays it on the state before the move,
#: the life cost included, and ends the episode on the step taken *from* the bucket or a
#: shark (the authors' notebook).
REWARD_TIMINGS = ("arrival", "departure")

#: Action index -> name in the default order (``GoldfishLayout.action_order``). ``down``
#: moves towards the default shark row.
ACTION_NAMES = ("up", "down", "left", "right")
#: Action index -> (dx, dy), in the default order.
ACTION_DELTAS = ((0, -1), (0, 1), (-1, 0), (1, 0))
#: Move name -> (dx, dy).
MOVES = dict(zip(ACTION_NAMES, ACTION_DELTAS))
#: The authors' notebook's action order: 0 y-1, 1 x-1, 2 y+1, 3 x+1
#: (``synthetic/Grid.ipynb``; ``../shared/notes/goldfish-notebook.md``).
NOTEBOOK_ACTION_ORDER = ("up", "left", "down", "right")


@dataclass(frozen=True)
class GoldfishLayout:
    """A Goldfish grid: its size, start cell, bucket cell, shark cells and rewards.

    ``transition`` is the layout's true model as a pure batched function, which a
    world-model env can wrap (the paper gives GATS the exact model in this study).
    """

    width: int = 10
    height: int = 10
    start: tuple[int, int] = (0, 0)
    bucket: tuple[int, int] = (9, 0)
    #: ``None`` means the default: every cell of the last row.
    sharks: tuple[tuple[int, int], ...] | None = None
    bucket_reward: float = 1.0
    shark_reward: float = -1.0
    step_cost: float = 0.05
    max_steps: int = 100
    gamma: float = 0.99
    reward_on: str = "arrival"
    #: Which move each action index is (a permutation of ``ACTION_NAMES``): the Q
    #: network's output ``i`` is move ``action_order[i]``, and a first-best tie-break
    #: prefers the earlier index.
    action_order: tuple[str, ...] = ACTION_NAMES
    _shark_cells: tuple[tuple[int, int], ...] = field(init=False, repr=False)

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError(f"grid size must be positive, got {self.width}x{self.height}")
        sharks = self.sharks
        if sharks is None:
            sharks = tuple((x, self.height - 1) for x in range(self.width))
        sharks = tuple(tuple(int(c) for c in s) for s in sharks)
        for name, cell in [("start", self.start), ("bucket", self.bucket), *[("shark", s) for s in sharks]]:
            if len(cell) != 2 or not (0 <= cell[0] < self.width and 0 <= cell[1] < self.height):
                raise ValueError(
                    f"{name} cell {tuple(cell)} is outside the {self.width}x{self.height} grid "
                    f"(x in [0, {self.width - 1}], y in [0, {self.height - 1}])"
                )
        if tuple(self.bucket) in sharks:
            raise ValueError(f"the bucket {tuple(self.bucket)} cannot also be a shark cell")
        if tuple(self.start) in sharks or tuple(self.start) == tuple(self.bucket):
            raise ValueError(f"the start {tuple(self.start)} must not be a terminal cell")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.reward_on not in REWARD_TIMINGS:
            raise ValueError(f"reward_on must be one of {REWARD_TIMINGS}, got {self.reward_on!r}")
        order = tuple(str(a) for a in self.action_order)
        if sorted(order) != sorted(ACTION_NAMES):
            raise ValueError(f"action_order must be a permutation of {list(ACTION_NAMES)}, got {list(order)}")
        object.__setattr__(self, "action_order", order)
        object.__setattr__(self, "_shark_cells", sharks)

    @property
    def action_deltas(self) -> tuple[tuple[int, int], ...]:
        """Action index -> (dx, dy) in this layout's ``action_order``."""
        return tuple(MOVES[a] for a in self.action_order)

    @property
    def shark_cells(self) -> tuple[tuple[int, int], ...]:
        return self._shark_cells

    @property
    def num_states(self) -> int:
        return self.width * self.height

    def terminal_grid(self, device=None) -> torch.Tensor:
        """``[width, height]`` int8 grid: 0 empty, 1 bucket, -1 shark."""
        grid = torch.zeros(self.width, self.height, dtype=torch.int8, device=device)
        for x, y in self._shark_cells:
            grid[x, y] = -1
        grid[self.bucket[0], self.bucket[1]] = 1
        return grid

    def all_cells(self) -> torch.Tensor:
        """Every cell ``(x, y)``, int64 ``[width * height, 2]``; cell ``(x, y)`` is row
        ``x * height + y`` (:meth:`cell_index`)."""
        xs, ys = torch.meshgrid(torch.arange(self.width), torch.arange(self.height), indexing="ij")
        return torch.stack([xs, ys], -1).reshape(-1, 2)

    def cell_index(self, position: torch.Tensor) -> torch.Tensor:
        """Row of ``position`` ``[..., 2]`` in :meth:`all_cells`."""
        return position[..., 0] * self.height + position[..., 1]

    def live_cells(self) -> torch.Tensor:
        """The cells a fish can act from: all but the bucket and sharks when rewards come on
        arrival (the episode ends on entering them); every cell when they come on departure."""
        cells = self.all_cells()
        if self.reward_on == "departure":
            return cells
        grid = self.terminal_grid()
        return cells[grid[cells[:, 0], cells[:, 1]] == 0]

    def transition(
        self, position: torch.Tensor, action: torch.Tensor, grid: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The true model: ``(position [..., 2] int64, action [...] int64)`` ->
        ``(next_position [..., 2], reward [...] float32, terminated [...] bool)``.

        Pure and batched over any leading shape. ``grid`` (from ``terminal_grid``)
        can be passed to avoid rebuilding it on every call.
        """
        if grid is None:
            grid = self.terminal_grid(position.device)
        deltas, upper, rewards = self._constants(position.device, position.dtype)
        nxt = torch.minimum((position + deltas[action]).clamp_(min=0), upper)
        # Arrival: the reward of the cell moved into; departure: of the cell moved from.
        paid = nxt if self.reward_on == "arrival" else position
        cell = grid[paid[..., 0], paid[..., 1]]
        # cell codes 0 (water), 1 (bucket), -1 (shark) index rewards[0], [1], [-1].
        reward = rewards[cell.long()]
        terminated = cell != 0
        if self.reward_on == "departure":  # the notebook charges the life cost on the last step too
            reward = reward - self.step_cost * terminated
        return nxt, reward, terminated

    def terminal_kind(self, position: torch.Tensor, next_position: torch.Tensor,
                      grid: torch.Tensor | None = None) -> torch.Tensor:
        """Cell code (1 bucket, -1 shark, 0 none) of the cell that ends a step
        ``position -> next_position``: the cell arrived in or departed from."""
        grid = self.terminal_grid(position.device) if grid is None else grid
        paid = next_position if self.reward_on == "arrival" else position
        return grid[paid[..., 0], paid[..., 1]]

    def transition_table(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The true model over every cell (rows of :meth:`all_cells`) and action:
        ``(next row [C, A] int64, reward [C, A] float64, 1 - terminated [C, A] float64)``."""
        cells = self.all_cells()
        grid = self.terminal_grid()
        steps = [self.transition(cells, torch.full((cells.shape[0],), a), grid) for a in range(len(self.action_order))]
        nxt = torch.stack([self.cell_index(s[0]) for s in steps], 1)
        reward = torch.stack([s[1] for s in steps], 1).double()
        cont = (~torch.stack([s[2] for s in steps], 1)).double()
        return nxt, reward, cont

    def best_and_worst_return(self) -> tuple[float, float]:
        """The highest and lowest undiscounted episode return any policy can get from the
        start within ``max_steps`` (exact, by dynamic programming): the range a return,
        and a confidence interval of a mean return, lies in."""
        nxt, reward, cont = self.transition_table()
        best = torch.zeros(nxt.shape[0], dtype=torch.float64)
        worst = best.clone()
        for _ in range(self.max_steps):
            best = (reward + cont * best[nxt]).max(-1).values
            worst = (reward + cont * worst[nxt]).min(-1).values
        start = int(self.cell_index(torch.tensor(self.start)))
        return float(best[start]), float(worst[start])

    def _constants(self, device, dtype):
        # Cached: building these tensors on every call cost more than the step itself.
        cache = self.__dict__.setdefault("_cache", {})
        key = (str(device), dtype)
        if key not in cache:
            cache[key] = (
                torch.as_tensor(self.action_deltas, dtype=dtype, device=device),
                torch.tensor([self.width - 1, self.height - 1], dtype=dtype, device=device),
                torch.tensor([-self.step_cost, self.bucket_reward, self.shark_reward], dtype=torch.float32,
                             device=device),
            )
        return cache[key]

    def q_star(self, gamma: float | None = None, *, tol: float = 1e-7, max_iters: int = 10_000) -> torch.Tensor:
        """Exact optimal action values by value iteration, ``[width, height, 4]``
        (indexed ``[x, y, action]``), for the model without its time limit.

        Terminal transitions end the sum. With rewards on arrival the values of the bucket
        and shark cells themselves are never used and are left as computed.
        """
        gamma = self.gamma if gamma is None else gamma
        nxt_index, reward, cont = self.transition_table()
        q = torch.zeros_like(reward)
        for _ in range(max_iters):
            new = reward + gamma * cont * q.max(-1).values[nxt_index]
            delta = (new - q).abs().max()
            q = new
            if delta < tol:
                break
        return q.reshape(self.width, self.height, -1).float()

    def render(self, positions: Iterable[Sequence[int]] = (), cell_px: int = 24) -> np.ndarray:
        """RGB image (``uint8 [H*cell_px, W*cell_px, 3]``) of the grid, with a fish
        drawn at each of ``positions``."""
        water, shark, bucket, fish, line = (
            np.array(c, dtype=np.uint8)
            for c in ((30, 90, 170), (200, 40, 40), (240, 200, 30), (255, 140, 0), (20, 50, 110))
        )
        img = np.empty((self.height * cell_px, self.width * cell_px, 3), dtype=np.uint8)
        img[:] = water

        def paint(x, y, color, margin=0):
            img[y * cell_px + margin : (y + 1) * cell_px - margin, x * cell_px + margin : (x + 1) * cell_px - margin] = color

        for x, y in self._shark_cells:
            paint(x, y, shark, 1)
        paint(*self.bucket, bucket, 1)
        for pos in positions:
            paint(int(pos[0]), int(pos[1]), fish, cell_px // 4)
        img[::cell_px, :] = line
        img[:, ::cell_px] = line
        return img


class GoldfishEnv(EnvBase):
    """Batched Goldfish-and-gold-bucket gridworld.

    Reads ``"action"`` (categorical int64 index in the layout's ``action_order``, by default
    ``ACTION_NAMES``, or a
    one-hot vector when ``action_encoding="one_hot"``).
    Writes ``"observation"`` (float32 ``[*B, 2]``: the position scaled to [0, 1], or
    with ``observation="raw"`` the integer coordinates as floats),
    ``"position"`` (int64 ``[*B, 2]``, the exact state, usable as a hash key),
    ``"step_count"`` (int64 ``[*B, 1]``), ``"reward"`` (float32 ``[*B, 1]``) and
    ``"done"``/``"terminated"``/``"truncated"`` (bool ``[*B, 1]``).

    Args:
        layout: the grid (default: the paper's 10x10 layout).
        batch_size: number of independent fish, e.g. ``[16]``.
        device: any torch device; all work stays on it.
        action_encoding: ``"categorical"`` (default) or ``"one_hot"``.
        observation: ``"unit"`` (default) or ``"raw"`` (see :data:`OBSERVATIONS`).
    """

    def __init__(
        self,
        layout: GoldfishLayout | None = None,
        *,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = "cpu",
        action_encoding: str = "categorical",
        observation: str = "unit",
    ):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.layout = layout if layout is not None else GoldfishLayout()
        if action_encoding not in ("categorical", "one_hot"):
            raise ValueError(f"action_encoding must be 'categorical' or 'one_hot', got {action_encoding!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
        self.action_encoding = action_encoding
        self.observation = observation
        self._grid = self.layout.terminal_grid(self.device)
        # "raw" divides by 1: one code path, and the raw coordinates pass unchanged.
        self._scale = torch.tensor(
            [max(self.layout.width - 1, 1), max(self.layout.height - 1, 1)] if observation == "unit" else [1, 1],
            dtype=torch.float32, device=self.device,
        )
        self._make_specs()

    def _make_specs(self):
        bs = self.batch_size
        lay = self.layout
        n = len(ACTION_NAMES)
        if self.action_encoding == "one_hot":
            self.action_spec = OneHot(n, shape=(*bs, n), device=self.device)
        else:
            self.action_spec = Categorical(n, shape=bs, device=self.device)
        self.observation_spec = Composite(
            observation=Bounded(
                torch.zeros(*bs, 2),
                (torch.tensor([lay.width - 1, lay.height - 1], dtype=torch.float32) / self._scale).expand(*bs, 2).clone(),
                shape=(*bs, 2), dtype=torch.float32, device=self.device,
            ),
            position=Bounded(
                torch.zeros(*bs, 2, dtype=torch.int64),
                torch.tensor([lay.width - 1, lay.height - 1], dtype=torch.int64).expand(*bs, 2).clone(),
                shape=(*bs, 2),
                dtype=torch.int64,
                device=self.device,
            ),
            step_count=Bounded(0, lay.max_steps, shape=(*bs, 1), dtype=torch.int64, device=self.device),
            shape=bs,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=self.device)
        self.full_done_spec = done_spec(bs, self.device)

    # The true model, exposed for world-model envs and value iteration.
    def transition(self, position: torch.Tensor, action: torch.Tensor):
        """Pure batched true model; see :meth:`GoldfishLayout.transition`."""
        return self.layout.transition(position, action, self._grid.to(position.device))

    def observation_from_position(self, position: torch.Tensor) -> torch.Tensor:
        return position.to(torch.float32) / self._scale.to(position.device)

    def action_index(self, action: torch.Tensor) -> torch.Tensor:
        """Categorical index of an action in this env's encoding."""
        return decode_actions(action, self.action_spec_unbatched)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        start = torch.tensor(self.layout.start, dtype=torch.int64, device=self.device).expand(*bs, 2)
        position = start.clone()
        step_count = torch.zeros(*bs, 1, dtype=torch.int64, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys() and "position" in tensordict.keys():
            # Partial reset with the current state at hand: keep the sub-envs that are
            # not being reset (TorchRL's maybe_reset passes only "_reset" and merges
            # the result itself, so the state is not always here).
            mask = tensordict.get("_reset").reshape(*bs, 1)
            position = torch.where(mask, position, tensordict.get("position"))
            step_count = torch.where(mask, step_count, tensordict.get("step_count"))
        done = torch.zeros(*bs, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self.observation_from_position(position),
                "position": position,
                "step_count": step_count,
                "done": done,
                "terminated": done.clone(),
                "truncated": done.clone(),
            },
            batch_size=bs,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = tensordict.get("position")
        action = self.action_index(tensordict.get("action"))
        nxt, reward, terminated = self.transition(position, action)
        step_count = tensordict.get("step_count") + 1
        terminated = terminated.unsqueeze(-1)
        truncated = (step_count >= self.layout.max_steps) & ~terminated
        return TensorDict(
            {
                "observation": self.observation_from_position(nxt),
                "position": nxt,
                "step_count": step_count,
                "reward": reward.unsqueeze(-1),
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None):
        # The gridworld is deterministic: nothing to seed.
        return seed

    def render(self, tensordict: TensorDictBase | None = None, cell_px: int = 24) -> np.ndarray:
        """RGB array of the grid with every fish of ``tensordict`` (or the start cell)."""
        if tensordict is None:
            positions = [self.layout.start]
        else:
            positions = tensordict.get("position").reshape(-1, 2).tolist()
        return self.layout.render(positions, cell_px=cell_px)
