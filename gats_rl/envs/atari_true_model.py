"""The real Atari emulator as a model env: a planner's tree expanded on ALE itself.

:class:`AtariTrueModelEnv` is a :class:`~gats_rl.envs.true_model.TrueModelEnv` whose
model restores each node's emulator state (ALE's ``cloneState`` / ``restoreState``,
carried as a uint8 row under ``"ale_state"``), steps it with :class:`AtariEnv`'s own
frame skip, max-pool and resize, and clones the state reached. So
:class:`~gats_rl.planners.TreeSearchPolicy` and :class:`~gats_rl.planners.UCTSearchPolicy`
plan on the true game unchanged, from the roots an ``AtariEnv(..., ale_state=True)``
writes, and the GDM's errors can be measured where the planner uses them: the same tree
on :class:`~gats_rl.envs.gdm_env.GATSWorldModelEnv` and on this env.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, OneHot

from gats_rl.conversions import decode_actions
from gats_rl.envs.atari import (
    AtariEnv,
    ale_state_size,
    atari_game_info,
    check_mode_difficulty,
    decode_ale_state,
    encode_ale_state,
    load_game,
    pooled_frame,
    resolve_actions,
    skipped_step,
)
from gats_rl.envs.true_model import TrueModelEnv

__all__ = ["AtariTrueModelEnv", "AtariEmulatorModel"]

_STACK, _FRAME = 4, 84


class AtariEmulatorModel(TensorDictModuleBase):
    """One ALE emulator as a deterministic model, for any number of states per call.

    Reads ``"pixels"`` (uint8 ``[..., 4, 84, 84]``), ``"ale_state"`` (uint8 ``[..., S]``)
    and ``"action"``; writes the next ``"pixels"`` and ``"ale_state"``, ``"reward"``
    (``[..., 1]``, clipped to {-1, 0, 1} with ``clip_rewards``) and ``"terminated"``
    (the game is over, ``[..., 1]``).

    The states are stepped one after another on one emulator: ALE has no batched
    restore, and ale-py's vector env neither restores nor clones states. A call is still
    one call per tree level. Build it through :class:`AtariTrueModelEnv`.
    """

    in_keys = ["pixels", "ale_state", "action"]
    out_keys = ["pixels", "ale_state", "reward", "terminated"]

    def __init__(self, rom: str, action_names: Sequence[str], action_spec, *, mode=None, difficulty=None,
                 frame_skip: int = 4, sticky_actions: float = 0.0, clip_rewards: bool = True, seed: int = 0):
        import ale_py

        super().__init__()
        # The real env's "ale" backend's setup, frame skip and pooling (no episode frame
        # limit: a model has none; the real env keeps its truncation).
        self.ale = load_game(rom, mode=mode, difficulty=difficulty, sticky=sticky_actions, seed=seed)
        h, w = self.ale.getScreenDims()
        self.pool = np.zeros((2, h, w), dtype=np.uint8)
        self.action_ids = [ale_py.Action.__members__[n] for n in action_names]
        self.action_spec = action_spec
        self.frame_skip, self.clip_rewards = int(frame_skip), bool(clip_rewards)
        self.include_rng = float(sticky_actions) > 0
        self.state_size = ale_state_size(rom, self.include_rng)

    def start_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The game's reset state (no no-op starts): its frame stack and state row."""
        self.ale.reset_game()
        self.ale.getScreenGrayscale(self.pool[0])
        self.pool[1] = self.pool[0]
        stack = np.repeat(pooled_frame(self.pool)[None], _STACK, axis=0)
        row = np.zeros(self.state_size, dtype=np.uint8)
        encode_ale_state(self.ale.cloneState(include_rng=self.include_rng), row)
        return stack, row

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        pixels = tensordict.get("pixels")
        states = tensordict.get("ale_state")
        if states.shape[-1] != self.state_size:
            raise ValueError(f"ale_state rows of {states.shape[-1]} bytes, but this game's model keeps "
                             f"{self.state_size}: states from another game, or from an env with other sticky actions")
        action = decode_actions(tensordict.get("action"), self.action_spec).reshape(-1).cpu().numpy()
        stacks = pixels.reshape(-1, _STACK, _FRAME, _FRAME).cpu().numpy()
        rows = states.reshape(-1, self.state_size).cpu().numpy()
        n = rows.shape[0]
        nxt, nxt_rows = np.empty_like(stacks), np.empty_like(rows)
        reward = np.zeros(n, dtype=np.float32)
        over = np.zeros(n, dtype=bool)
        ale, pool, ids = self.ale, self.pool, self.action_ids
        for i in range(n):  # (one emulator, one state at a time: see the class docstring)
            ale.restoreState(decode_ale_state(rows[i]))
            reward[i], over[i] = skipped_step(ale, ids[int(action[i])], self.frame_skip, pool)
            nxt[i, :-1] = stacks[i, 1:]
            nxt[i, -1] = pooled_frame(pool)
            encode_ale_state(ale.cloneState(include_rng=self.include_rng), nxt_rows[i])
        if self.clip_rewards:
            reward = np.sign(reward)
        device = pixels.device
        tensordict.set("pixels", torch.from_numpy(nxt).reshape(pixels.shape).to(device))
        tensordict.set("ale_state", torch.from_numpy(nxt_rows).reshape(states.shape).to(device))
        tensordict.set("reward", torch.from_numpy(reward).reshape(*shape, 1).to(device))
        tensordict.set("terminated", torch.from_numpy(over).reshape(*shape, 1).to(device))
        return tensordict


class AtariTrueModelEnv(TrueModelEnv):
    """The real game as a batch-unlocked TorchRL model env (the true model of Atari).

    State: ``"pixels"`` (uint8 ``[..., 4, 84, 84]``, as :class:`AtariEnv` writes it) and
    ``"ale_state"`` (uint8 ``[..., S]``, as ``AtariEnv(..., ale_state=True)`` writes it).
    A step writes under ``"next"`` the next ``"pixels"`` and ``"ale_state"``, the
    (clipped) ``"reward"``, ``"terminated"`` (game over), ``"done"`` and ``"truncated"``
    (False: the real env keeps the episode's frame limit). A reset returns the states it
    is given, or the game's reset state.

    Build it like the real env (:meth:`from_env` copies one's settings). The settings
    that change a step must match the env whose states it steps: game, mode, difficulty,
    frame skip, action set, reward clipping, sticky actions.

    Args:
        game, mode, difficulty, frame_skip, action_set, clip_rewards, sticky_actions,
        action_encoding: as for :class:`AtariEnv`.
        seed: the emulator's seed (its random generator matters with sticky actions only,
            and then the states carry it).
    """

    def __init__(self, game: str = "Pong", *, mode: int | None = None, difficulty: int | None = None,
                 frame_skip: int = 4, action_set="minimal", clip_rewards: bool = True, sticky_actions: float = 0.0,
                 action_encoding: str = "categorical", seed: int = 0, device: torch.device | str = "cpu"):
        info = atari_game_info(game)
        check_mode_difficulty(info, mode, difficulty)
        if int(frame_skip) < 1:
            raise ValueError(f"frame_skip must be >= 1, got {frame_skip!r}")
        if action_encoding not in ("categorical", "one_hot"):
            raise ValueError(f"action_encoding must be 'categorical' or 'one_hot', got {action_encoding!r}")
        names, _ = resolve_actions(info, action_set)  # (ALE acts any legal action, minimal or not)
        n = len(names)
        action_spec = OneHot(n, device=device) if action_encoding == "one_hot" else Categorical(n, device=device)
        model = AtariEmulatorModel(info["rom"], names, action_spec, mode=mode, difficulty=difficulty,
                                   frame_skip=frame_skip, sticky_actions=sticky_actions, clip_rewards=clip_rewards,
                                   seed=seed)
        obs_spec = Composite(
            pixels=Bounded(0, 255, shape=(_STACK, _FRAME, _FRAME), dtype=torch.uint8, device=device),
            ale_state=Bounded(0, 255, shape=(model.state_size,), dtype=torch.uint8, device=device),
        )
        stack, row = model.start_state()
        start = obs_spec.zero()
        start["pixels"], start["ale_state"] = torch.from_numpy(stack), torch.from_numpy(row)
        super().__init__(model, obs_spec, action_spec, start_state=start, device=device)
        self.game, self.rom, self.action_names = game, info["rom"], names
        self.mode, self.difficulty = mode, difficulty

    @classmethod
    def from_env(cls, env: AtariEnv, **kwargs) -> AtariTrueModelEnv:
        """The true model of ``env``: its game, mode, difficulty, frame skip, action set,
        reward clipping, sticky actions and action encoding."""
        if not isinstance(env, AtariEnv):
            raise TypeError(f"from_env takes an AtariEnv, got {type(env).__name__}")
        settings = dict(mode=env.mode, difficulty=env.difficulty, frame_skip=env.frame_skip,
                        action_set=list(env.action_names), clip_rewards=env.clip_rewards,
                        sticky_actions=env.sticky_actions, action_encoding=env.action_encoding, device=env.device)
        return cls(env.game, **{**settings, **kwargs})
