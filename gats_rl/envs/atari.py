"""Atari games with the DQN preprocessing of Mnih et al. (2015), as a batched TorchRL env.

Why not ``GymEnv`` + TorchRL transforms: on a 2-core CPU that chain runs Pong at
about 1,000 steps/s against about 2,200 for ALE's own native preprocessing (see
``docs/benchmarks.md``), and every experiment here is bounded by env speed. So the
per-frame work (frame skip, max-pool of the last two frames, grayscale, 84x84
resize, frame stack) happens in native code, and this class only moves the
resulting uint8 stacks into tensordicts. The result is a plain ``EnvBase`` with a
batch dimension, so TorchRL's collectors, transforms and replay buffers apply.

Two backends do the per-frame work:

* ``"vector"``: ale-py's ``AtariVectorEnv`` (C++, a pool of worker threads, by default
  one per usable core and at most one per env). The fastest for 2+ envs, but it has no
  game mode or difficulty setting.
* ``"ale"``: one ``ALEInterface`` per env, frames pooled and resized with numpy/cv2.
  Supports every mode and difficulty the ROM offers, and is the faster one for a
  single env (no thread hand-off: 1,900 vs 1,380 steps/s through a collector, see
  ``docs/benchmarks.md``).

``backend="auto"`` picks ``"ale"`` for one env or when a mode or difficulty is asked
for, ``"vector"`` otherwise.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from functools import cache

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from gats_rl.conversions import decode_actions
from gats_rl.envs.specs import done_spec

__all__ = ["AtariEnv", "make_atari_env", "atari_game_info", "available_games", "REDUCED_ACTION_SETS",
           "ale_state_size", "encode_ale_state", "decode_ale_state", "skipped_step", "pooled_frame", "load_game",
           "check_mode_difficulty", "resolve_actions"]

#: Reduced action sets by game, as ALE action names. Pong's is the paper's stay/up/down.
REDUCED_ACTION_SETS: dict[str, tuple[str, ...]] = {
    "pong": ("NOOP", "RIGHT", "LEFT"),
    "breakout": ("NOOP", "FIRE", "RIGHT", "LEFT"),
    "freeway": ("NOOP", "UP", "DOWN"),
}

_FRAME = 84
_STACK = 4


def _snake_case(game: str) -> str:
    """'ALE/CrazyClimber-v5', 'CrazyClimber', 'crazy_climber' -> 'crazy_climber'."""
    name = game.strip()
    if name.startswith("ALE/"):
        name = name[4:]
    name = re.sub(r"-v\d+$", "", name)
    name = re.sub(r"NoFrameskip$", "", name)
    if "_" not in name and any(c.isupper() for c in name):
        name = re.sub(r"(?<!^)(?=[A-Z])", "_", name)
    return name.lower()


@cache
def available_games() -> tuple[str, ...]:
    """ALE ROM ids (snake_case) shipped with the installed ale-py."""
    from ale_py import roms

    return tuple(sorted(roms.get_all_rom_ids()))


def _resolve_game(game: str) -> str:
    rom = _snake_case(game)
    if rom not in available_games():
        close = [g for g in available_games() if g.startswith(rom[:3])]
        hint = f" Did you mean one of {close}?" if close else ""
        raise ValueError(
            f"unknown Atari game {game!r} (looked for ROM {rom!r}).{hint} "
            f"Available games: {', '.join(available_games())}"
        )
    return rom


def _new_ale(seed: int | None = None):
    import ale_py

    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    if seed is not None:
        ale.setInt("random_seed", int(seed) % (2**31))
    return ale


#: Bytes kept per ALE state beyond the game's reset state: a state's serialised length
#: varies by a few dozen bytes with the random generator's state.
_STATE_SLACK = 1024


@cache
def ale_state_size(rom: str, include_rng: bool = False) -> int:
    """Bytes of the uint8 row that holds one ALE state of ``rom`` (:func:`encode_ale_state`):
    a 4-byte length, then ``ALEState.serialize()`` of up to the reset state's length plus
    a slack. The same for the real env and the model env of one game."""
    from ale_py import roms

    ale = _new_ale(0)
    ale.loadROM(roms.get_rom_path(rom))
    n = 4 + len(ale.cloneState(include_rng=include_rng).serialize()) + _STATE_SLACK
    return -(-n // 64) * 64


def encode_ale_state(state, row: np.ndarray) -> None:
    """Writes ``state`` (an ``ale_py.ALEState``) into the uint8 ``row``: its length as 4
    little-endian bytes, its bytes, zeros after, so that equal states are equal rows (a
    transposition key). Raises a ValueError when it does not fit."""
    data = state.serialize()
    if len(data) + 4 > row.size:
        raise ValueError(f"an ALE state of {len(data)} bytes does not fit a state row of {row.size} bytes "
                         f"(ale_state_size's slack is {_STATE_SLACK} bytes beyond the reset state)")
    row[:4] = np.frombuffer(len(data).to_bytes(4, "little"), dtype=np.uint8)
    row[4:4 + len(data)] = np.frombuffer(data, dtype=np.uint8)
    row[4 + len(data):] = 0


def decode_ale_state(row: np.ndarray):
    """The ``ale_py.ALEState`` held by a row of :func:`encode_ale_state`."""
    import ale_py

    n = int.from_bytes(row[:4].tobytes(), "little")
    if not 0 < n <= row.size - 4:
        raise ValueError(f"this row does not hold an ALE state (its length field says {n} bytes, the row has "
                         f"{row.size}); rows come from an AtariEnv built with ale_state=True or an AtariTrueModelEnv")
    return ale_py.ALEState(row[4:4 + n].tobytes())


def skipped_step(ale, action, frame_skip: int, pool: np.ndarray) -> tuple[float, bool]:
    """One agent step on ``ale``: ``action`` repeated ``frame_skip`` times, stopping when the
    game ends; returns the summed reward and whether the game is over. The step's last two
    screens go into ``pool`` (``[2, h, w]``), whose max is the step's frame. When the step
    shows fewer than two screens (``frame_skip=1``, or a game that ends on its first
    frame) both rows hold its last screen, so that the frame depends on this step alone:
    what lets :class:`~gats_rl.envs.atari_true_model.AtariTrueModelEnv` step any state.
    "Over" is the game's own end, not the episode frame limit (a truncation)."""
    reward, taken = 0.0, 0
    for k in range(frame_skip):
        reward += ale.act(action)
        if k >= frame_skip - 2:
            ale.getScreenGrayscale(pool[taken])
            taken += 1
        if ale.game_over():
            break
    if taken == 0:
        ale.getScreenGrayscale(pool[0])
    if taken < 2:
        pool[1] = pool[0]
    # ale.game_over() also counts max_num_frames_per_episode's cut (with_truncation=True by
    # default in ale-py 0.12): the game is over only when the game itself ends.
    return reward, ale.game_over(with_truncation=False)


def pooled_frame(pool: np.ndarray) -> np.ndarray:
    """The 84x84 frame of a step: the max of its last two screens, resized (cv2's area
    interpolation, as in Mnih et al.'s preprocessing)."""
    import cv2

    return cv2.resize(np.maximum(pool[0], pool[1]), (_FRAME, _FRAME), interpolation=cv2.INTER_AREA)


@cache
def atari_game_info(game: str) -> dict:
    """Modes, difficulties and action sets of a game, read from ALE."""
    from ale_py import roms

    rom = _resolve_game(game)
    ale = _new_ale()
    ale.loadROM(roms.get_rom_path(rom))
    return {
        "rom": rom,
        "modes": tuple(int(m) for m in ale.getAvailableModes()),
        "difficulties": tuple(int(d) for d in ale.getAvailableDifficulties()),
        "minimal_actions": tuple(a.name for a in ale.getMinimalActionSet()),
        "legal_actions": tuple(a.name for a in ale.getLegalActionSet()),
    }


def load_game(rom: str, *, mode=None, difficulty=None, sticky: float = 0.0, max_frames: int = 0, seed=None):
    """An ``ALEInterface`` with ``rom`` loaded as the ``"ale"`` backend plays it: one frame
    per ``act``, the given sticky-action probability, mode and difficulty, and episode
    frame limit (0: none)."""
    from ale_py import roms

    ale = _new_ale(seed)
    ale.setFloat("repeat_action_probability", float(sticky))
    ale.setInt("frame_skip", 1)
    ale.setInt("max_num_frames_per_episode", int(max_frames))
    ale.loadROM(roms.get_rom_path(rom))
    if mode is not None:
        ale.setMode(int(mode))
    if difficulty is not None:
        ale.setDifficulty(int(difficulty))
    return ale


def check_mode_difficulty(info: dict, mode, difficulty) -> None:
    """Raises a ValueError naming a mode or difficulty the game (:func:`atari_game_info`)
    lacks, and those it offers."""
    for what, value, allowed in (("mode", mode, info["modes"]), ("difficulty", difficulty, info["difficulties"])):
        if value is not None and int(value) not in allowed:
            raise ValueError(f"{what} {value!r} is not available for {info['rom']!r}; it offers {what} values "
                             f"{list(allowed)}")


def resolve_actions(info: dict, action_set) -> tuple[tuple[str, ...], bool]:
    """The action names ``action_set`` (``"minimal"``, ``"full"``, ``"reduced"`` or a list of
    names or ALE indices) stands for in the game of ``info``, and whether any is outside
    the minimal set. Raises a ValueError naming a bad value and what is allowed."""
    minimal, legal = info["minimal_actions"], info["legal_actions"]
    if action_set in (None, "minimal"):
        return minimal, False
    if action_set == "full":
        return legal, True
    if action_set == "reduced":
        if info["rom"] not in REDUCED_ACTION_SETS:
            raise ValueError(
                f"no reduced action set is defined for {info['rom']!r}; games with one: "
                f"{sorted(REDUCED_ACTION_SETS)}. Pass a list of action names instead, from {list(legal)}"
            )
        action_set = REDUCED_ACTION_SETS[info["rom"]]
    if isinstance(action_set, str):
        raise ValueError(
            f"action_set must be 'minimal', 'full', 'reduced' or a list of action names, got {action_set!r}"
        )
    names = []
    for a in action_set:
        name = legal[a] if isinstance(a, int) else str(a).upper()
        if name not in legal:
            raise ValueError(f"action {a!r} is not an ALE action; legal actions: {list(legal)}")
        names.append(name)
    return tuple(names), not all(n in minimal for n in names)


def vector_threads(num_envs: int, num_threads: int | None = None) -> int:
    """Worker threads for the ``"vector"`` backend: ``num_threads`` if given, else one per
    core this process may run on (``os.sched_getaffinity``), at most one per env.

    ale-py's own default (``num_threads=0``) counts the machine's cores, also in a process
    restricted to fewer (``taskset``, a container's CPU set), and it never starts more
    threads than the machine has cores, so an explicit value is capped there too. The
    collector workers pass ``collector.worker_threads`` (default 1) here, so that 2 workers
    on 2 cores run 2 emulator threads, not 4.
    """
    if num_threads is not None:
        if int(num_threads) < 1:
            raise ValueError(f"num_threads must be >= 1 (or unset: one per usable core), got {num_threads!r}")
        # ale-py starts at most one thread per core of the machine, whatever it is asked.
        return min(int(num_threads), os.cpu_count() or 1)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(num_envs, cores))


class _VectorBackend:
    """ale-py's native vector env (C++ preprocessing, threaded)."""

    def __init__(self, rom, num_envs, action_names, full_action_space, *, noop_max, sticky, fire_reset,
                 max_frames, frame_skip, num_threads=None, pin_threads=False):
        from ale_py.vector_env import AtariVectorEnv

        self.env = AtariVectorEnv(
            rom,
            num_envs,
            num_threads=vector_threads(num_envs, num_threads),
            # ale-py pins its thread i to core (offset + i) % cores-of-the-machine: start at
            # the first core this process may use (a worker pinned by collector.pin_workers).
            thread_affinity_offset=min(os.sched_getaffinity(0)) if pin_threads else -1,
            frameskip=frame_skip,
            stack_num=_STACK,
            img_height=_FRAME,
            img_width=_FRAME,
            grayscale=True,
            maxpool=True,
            noop_max=noop_max,
            repeat_action_probability=sticky,
            full_action_space=full_action_space,
            use_fire_reset=fire_reset,
            reward_clipping=False,  # clipped here, so that the raw reward is logged too
            max_num_frames_per_episode=max_frames,
        )
        backend_names = [a.name for a in self.env.ale.get_action_set()]
        self.action_map = np.array([backend_names.index(n) for n in action_names], dtype=np.int32)
        self.num_envs = num_envs
        self._started = False

    def reset(self, mask: np.ndarray | None, seed: int | None):
        if mask is None or not self._started:
            obs, _ = self.env.reset(seed=seed)
            self._started = True
        else:
            obs, _ = self.env.reset(seed=seed, options={"reset_mask": mask})
        return obs

    def step(self, actions: np.ndarray):
        obs, reward, term, trunc, _ = self.env.step(self.action_map[actions])
        return obs, reward, term, trunc


class _ALEBackend:
    """One ALEInterface per env; supports modes and difficulties."""

    def __init__(self, rom, num_envs, action_names, full_action_space, *, mode, difficulty, noop_max, sticky,
                 fire_reset, max_frames, frame_skip, seed=None):
        import ale_py

        self.rom = rom
        self.num_envs = num_envs
        self.mode, self.difficulty = mode, difficulty
        self.noop_max, self.sticky, self.fire_reset = noop_max, sticky, fire_reset
        self.max_frames, self.frame_skip = max_frames, frame_skip
        self.all_actions = list(ale_py.Action.__members__.values())
        self.action_ids = [ale_py.Action.__members__[n] for n in action_names]
        self._build(seed)

    def _build(self, seed):
        self.rng = np.random.default_rng(seed)
        self.ales = []
        for i in range(self.num_envs):
            self.ales.append(load_game(self.rom, mode=self.mode, difficulty=self.difficulty, sticky=self.sticky,
                                       max_frames=self.max_frames, seed=None if seed is None else seed + i))
        h, w = self.ales[0].getScreenDims()
        self._pool = np.zeros((self.num_envs, 2, h, w), dtype=np.uint8)
        self.stack = np.zeros((self.num_envs, _STACK, _FRAME, _FRAME), dtype=np.uint8)
        self._has_fire = "FIRE" in [a.name for a in self.ales[0].getMinimalActionSet()]
        self._fire_id = self.all_actions[1]

    def _frame(self, i):
        return pooled_frame(self._pool[i])

    def states(self, include_rng: bool) -> np.ndarray:
        """Every env's ALE state as a uint8 row (:func:`encode_ale_state`), ``[N, S]``."""
        out = np.zeros((self.num_envs, ale_state_size(self.rom, include_rng)), dtype=np.uint8)
        for i, ale in enumerate(self.ales):
            encode_ale_state(ale.cloneState(include_rng=include_rng), out[i])
        return out

    def _reset_one(self, i):
        ale = self.ales[i]
        ale.reset_game()
        noops = int(self.rng.integers(0, self.noop_max + 1)) if self.noop_max > 0 else 0
        for _ in range(noops):
            ale.act(self.all_actions[0])
            if ale.game_over():
                ale.reset_game()
        if self.fire_reset and self._has_fire:
            ale.act(self._fire_id)
        ale.getScreenGrayscale(self._pool[i, 0])
        self._pool[i, 1] = self._pool[i, 0]
        self.stack[i] = self._frame(i)

    def reset(self, mask, seed):
        if seed is not None:
            self._build(seed)
        for i in range(self.num_envs):
            if mask is None or mask[i]:
                self._reset_one(i)
        return self.stack.copy()

    def step(self, actions):
        n = self.num_envs
        reward = np.zeros(n, dtype=np.float32)
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        skip = self.frame_skip
        for i in range(n):
            ale = self.ales[i]
            reward[i], term[i] = skipped_step(ale, self.action_ids[int(actions[i])], skip, self._pool[i])
            trunc[i] = not term[i] and 0 < self.max_frames <= ale.getEpisodeFrameNumber()
            self.stack[i, :-1] = self.stack[i, 1:]
            self.stack[i, -1] = self._frame(i)
        return self.stack.copy(), reward, term, trunc


class AtariEnv(EnvBase):
    """A batch of ALE games with DQN preprocessing, as one TorchRL env.

    Reads ``"action"`` (categorical int64, or one-hot with ``action_encoding="one_hot"``)
    indexing ``self.action_names``.
    Writes ``"pixels"`` (uint8 ``[N, 4, 84, 84]``: the 4 most recent max-pooled 84x84
    grayscale frames, oldest first), with ``ale_state=True`` ``"ale_state"`` (uint8
    ``[N, S]``: each game's emulator state, :func:`encode_ale_state`, what
    :class:`~gats_rl.envs.atari_true_model.AtariTrueModelEnv` plans from; ``"ale"`` backend only), ``"reward"`` (float32 ``[N, 1]``, clipped to
    {-1, 0, 1} when ``clip_rewards``), ``"reward_raw"`` (the unclipped game reward),
    ``"episode_reward"`` and ``"episode_reward_raw"`` (running returns of the current
    episode, for logging), and ``"done"``/``"terminated"``/``"truncated"``.

    Use :func:`make_atari_env` to build one; see the module docstring for backends.
    ``num_threads`` sets the ``"vector"`` backend's worker threads (``None``: one per
    usable core, at most one per env; :func:`vector_threads`); ``"auto"`` ignores it
    when it picks ``"ale"``. So does ``pin_threads``, which pins those threads, one core
    each (ale-py's ``thread_affinity_offset``). Pinned, the collector at 8 Pong envs on
    the 2-core VM of ``docs/benchmarks.md`` ran at 0.84 of ale-py's own loop (pinned too),
    against 0.69 unpinned; leave it off where other jobs pin their threads to the same cores.
    """

    # The frame skip happens in the backends: TorchRL's EnvBase would otherwise wrap an env
    # with a ``frame_skip`` attribute above 1 in a FrameSkipTransform, skipping twice.
    _has_frame_skip = True

    def __init__(
        self,
        game: str = "Pong",
        *,
        num_envs: int = 1,
        mode: int | None = None,
        difficulty: int | None = None,
        frame_skip: int = 4,
        noop_max: int = 30,
        sticky_actions: float = 0.0,
        action_set: str | Sequence[str | int] | None = "minimal",
        fire_reset: bool = False,
        clip_rewards: bool = True,
        max_episode_frames: int = 108_000,
        action_encoding: str = "categorical",
        backend: str = "auto",
        num_threads: int | None = None,
        pin_threads: bool = False,
        ale_state: bool = False,
        device: torch.device | str = "cpu",
    ):
        info = atari_game_info(game)
        self.game, self.rom = game, info["rom"]
        check_mode_difficulty(info, mode, difficulty)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not 0.0 <= sticky_actions <= 1.0:
            raise ValueError(f"sticky_actions is a probability in [0, 1], got {sticky_actions}")
        if action_encoding not in ("categorical", "one_hot"):
            raise ValueError(f"action_encoding must be 'categorical' or 'one_hot', got {action_encoding!r}")
        if num_threads is not None and backend == "ale":
            raise ValueError(f"num_threads={num_threads!r} sets the 'vector' backend's worker threads; the 'ale' "
                             "backend steps its games in this thread (leave num_threads unset, or use 'vector')")
        if pin_threads and backend == "ale":
            raise ValueError("pin_threads pins the 'vector' backend's worker threads; the 'ale' backend steps its "
                             "games in this thread (leave pin_threads off, or use 'vector')")
        if pin_threads and not hasattr(os, "sched_getaffinity"):
            raise ValueError("pin_threads needs os.sched_getaffinity (Linux); leave it off here")
        if backend == "auto":
            backend = "vector" if mode is None and difficulty is None and num_envs > 1 and not ale_state else "ale"
        if ale_state and backend != "ale":
            raise ValueError(f"ale_state=True writes each game's emulator state, which only the 'ale' backend can "
                             f"read; got backend={backend!r} (use 'ale' or 'auto')")
        if backend not in ("vector", "ale"):
            raise ValueError(f"backend must be 'auto', 'vector' or 'ale', got {backend!r}")
        if backend == "vector" and (mode is not None or difficulty is not None):
            raise ValueError("the 'vector' backend cannot set a mode or difficulty; use backend='ale' or 'auto'")
        threads = vector_threads(num_envs, num_threads)  # (checks a given value whatever the backend)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_threads = threads if backend == "vector" else None
        self.pin_threads = bool(pin_threads) and backend == "vector"
        self.mode, self.difficulty = mode, difficulty
        self.action_names, full = resolve_actions(info, action_set)
        self.action_encoding = action_encoding
        self.clip_rewards = clip_rewards
        self.backend_name = backend
        self.frame_skip, self.sticky_actions = int(frame_skip), float(sticky_actions)
        # With sticky actions the emulator's random generator is part of what a step does.
        self.ale_state = bool(ale_state)
        self._state_rng = self.sticky_actions > 0
        self._backend_kwargs = dict(
            noop_max=noop_max, sticky=sticky_actions, fire_reset=fire_reset, max_frames=max_episode_frames,
            frame_skip=frame_skip,
        )
        self._full_action_space = full
        self._seed = None
        self._pending_seed = None
        self._backend = self._make_backend(None)
        self._on_cpu = self.device.type == "cpu"
        # Running returns as numpy arrays: the per-step bookkeeping below is done in numpy,
        # whose ops cost ~1 us against torch's ~5 us dispatch at these sizes (the step's
        # non-emulator work at one env was 130 us, a quarter of the emulator's).
        self._episode_reward = np.zeros((num_envs, 1), dtype=np.float32)
        self._episode_reward_raw = np.zeros((num_envs, 1), dtype=np.float32)
        self._make_specs()

    def _make_backend(self, seed):
        if self.backend_name == "vector":
            return _VectorBackend(self.rom, self.batch_size[0], self.action_names, self._full_action_space,
                                  num_threads=self.num_threads, pin_threads=self.pin_threads,
                                  **self._backend_kwargs)
        return _ALEBackend(self.rom, self.batch_size[0], self.action_names, self._full_action_space,
                           mode=self.mode, difficulty=self.difficulty, seed=seed, **self._backend_kwargs)

    @property
    def num_actions(self) -> int:
        return len(self.action_names)

    def _make_specs(self):
        n, dev, na = self.batch_size[0], self.device, self.num_actions
        if self.action_encoding == "one_hot":
            self.action_spec = OneHot(na, shape=(n, na), device=dev)
            # The per-env spec, kept: TorchRL rebuilds ``action_spec_unbatched`` on every
            # access (about 70 us, a sixth of a frame-skipped step at one env).
            self._decode_spec = OneHot(na, device=dev)
        else:
            self.action_spec = Categorical(na, shape=(n,), device=dev)
            self._decode_spec = Categorical(na, device=dev)
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(n, _STACK, _FRAME, _FRAME), dtype=torch.uint8, device=dev),
            episode_reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            episode_reward_raw=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            shape=(n,),
            device=dev,
        )
        if self.ale_state:
            size = ale_state_size(self.rom, self._state_rng)
            self.observation_spec["ale_state"] = Bounded(0, 255, shape=(n, size), dtype=torch.uint8, device=dev)
        self.reward_spec = Composite(
            reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            reward_raw=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            shape=(n,),
            device=dev,
        )
        self.full_done_spec = done_spec((n,), dev)

    def _set_seed(self, seed: int | None):
        self._pending_seed = seed
        self._seed = seed
        return seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu().numpy().astype(bool)
        seed, self._pending_seed = self._pending_seed, None
        obs = self._backend.reset(None if seed is not None else mask, seed)
        if mask is None or seed is not None:
            self._episode_reward[:] = 0.0
            self._episode_reward_raw[:] = 0.0
        else:
            self._episode_reward[mask] = 0.0
            self._episode_reward_raw[mask] = 0.0
        n = self.batch_size[0]
        done = torch.zeros(n, 1, dtype=torch.bool)
        entries = {
            "pixels": torch.from_numpy(obs),
            "episode_reward": torch.from_numpy(self._episode_reward.copy()),
            "episode_reward_raw": torch.from_numpy(self._episode_reward_raw.copy()),
            "done": done,
            "terminated": done.clone(),
            "truncated": done.clone(),
        }
        if self.ale_state:
            entries["ale_state"] = torch.from_numpy(self._backend.states(self._state_rng))
        return self._as_tensordict(entries)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._as_tensordict(self._step_entries(tensordict)[0])

    def _step_entries(self, tensordict: TensorDictBase) -> tuple[dict, bool]:
        """The next step's entries as a dict of tensors, and whether any env is done."""
        action = decode_actions(tensordict.get("action"), self._decode_spec)
        obs, reward, term, trunc = self._backend.step(action.cpu().numpy())
        n = self.batch_size[0]
        raw = np.asarray(reward, dtype=np.float32).reshape(n, 1)
        clipped = np.sign(raw) if self.clip_rewards else raw
        # In place through locals: ``self.x += y`` would go through EnvBase.__setattr__,
        # whose spec checks cost more than the addition.
        episode_reward, episode_reward_raw = self._episode_reward, self._episode_reward_raw
        episode_reward += clipped
        episode_reward_raw += raw
        terminated = np.asarray(term, dtype=bool).reshape(n, 1)
        truncated = np.asarray(trunc, dtype=bool).reshape(n, 1) & ~terminated
        done = terminated | truncated
        entries = {
            "pixels": torch.from_numpy(obs),
            "reward": torch.from_numpy(clipped),
            "reward_raw": torch.from_numpy(raw),
            "episode_reward": torch.from_numpy(episode_reward.copy()),
            "episode_reward_raw": torch.from_numpy(episode_reward_raw.copy()),
            "done": torch.from_numpy(done),
            "terminated": torch.from_numpy(terminated),
            "truncated": torch.from_numpy(truncated),
        }
        if self.ale_state:
            entries["ale_state"] = torch.from_numpy(self._backend.states(self._state_rng))
        return entries, np.count_nonzero(done) > 0  # (count_nonzero: a third of any()'s call cost)

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        # A fused step + step_mdp + partial reset. EnvBase's generic version spends
        # ~300 us per call on key bookkeeping for arbitrary specs, more than the
        # emulator's own work for one frame-skipped step, and collectors call it once
        # per step. This env's keys are fixed, so the next root is built directly;
        # anything unusual (partial steps, preset "next", other devices) takes the
        # generic path.
        keys = tensordict.keys()
        if "_step" in keys or "next" in keys or tensordict.device != self.device:
            return super()._step_and_maybe_reset(tensordict)
        entries, any_done = self._step_entries(tensordict)
        tensordict._set_str("next", self._as_tensordict(entries), validated=True, inplace=False)
        root = {k: v for k, v in entries.items() if k not in ("reward", "reward_raw")}
        for key in keys:
            # step_mdp keeps other root entries (e.g. the collector's trajectory ids),
            # but not the action or the policy's outputs that the next step rewrites.
            if key not in root and key not in ("next", "action"):
                root[key] = tensordict._get_str(key, None)
        root = self._as_tensordict(root)
        if any_done:
            root = self.maybe_reset(root)
        return tensordict, root

    def _as_tensordict(self, data: dict) -> TensorDictBase:
        # ``_new_unsafe`` skips tensordict's per-entry validation: the entries are
        # built above with the right shapes, and the checked constructor costs
        # more per step than the emulator's own work at these step rates.
        if self._on_cpu:
            return TensorDict._new_unsafe(data, batch_size=self.batch_size, device=self.device)
        return TensorDict._new_unsafe(data, batch_size=self.batch_size).to(self.device)


def make_atari_env(
    game: str = "Pong",
    *,
    mode: int | None = None,
    difficulty: int | None = None,
    num_envs: int = 1,
    **kwargs,
) -> AtariEnv:
    """A TorchRL env for any ALE game with Mnih et al. (2015) preprocessing.

    Args:
        game: 'Pong', 'CrazyClimber', 'crazy_climber' or 'ALE/Pong-v5'.
        mode, difficulty: ALE game mode and difficulty (``None``: the ROM's default).
            A value the game lacks raises a ValueError listing what it offers.
        num_envs: envs stepped together as one batch ``[num_envs]``.
        **kwargs: see :class:`AtariEnv` (``sticky_actions=0.25`` for Machado et al.,
            ``action_set="reduced"`` for Pong's stay/up/down, ``backend``, ...).
    """
    return AtariEnv(game, mode=mode, difficulty=difficulty, num_envs=num_envs, **kwargs)
