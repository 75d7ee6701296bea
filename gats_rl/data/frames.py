"""Atari frames on disk for the world model: :func:`collect_frames` (``gats-rl collect``)
fills a TorchRL replay buffer (``LazyMemmapStorage``) with one env's transitions in time
order, episode ends kept in ``("next", "done")``, so
:func:`~gats_rl.data.samplers.sample_sequences` can cut windows that never cross an
episode; :func:`load_frame_buffer` reopens it without copying.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from tqdm.auto import tqdm

from gats_rl.data.persist import check_memmaps, check_plain_data, save_buffer
from gats_rl.data.replay import make_replay_buffer

__all__ = ["collect_frames", "load_frame_buffer", "STORED_KEYS"]

#: Entries of a collected transition that are kept on disk (the rest are logging aids).
STORED_KEYS = ("pixels", "action", ("next", "pixels"), ("next", "reward"), ("next", "reward_raw"),
               ("next", "done"), ("next", "terminated"), ("next", "truncated"), ("collector", "traj_ids"))

METADATA_FILE = "metadata.json"
BUFFER_DIR = "buffer"


def _resolve_dir(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not (path / METADATA_FILE).exists() or not (path / BUFFER_DIR).is_dir():
        raise ValueError(f"{what} {str(path)!r} holds no collected frames (expected {METADATA_FILE} and "
                         f"{BUFFER_DIR}/ written by `gats-rl collect`)")
    return path


def collect_frames(
    game: str,
    frames: int,
    out_dir: str | Path,
    *,
    mode: int | None = None,
    difficulty: int | None = None,
    policy: str = "random",
    dqn: tuple | None = None,
    eps: float | None = None,
    seed: int = 0,
    atari: dict | None = None,
    frames_per_batch: int = 1000,
    progress: bool = True,
) -> dict:
    """Plays ``frames`` env steps of one Atari env and stores them under ``out_dir``.

    ``policy`` is ``"random"`` (uniform actions), ``"tracker"`` (Pong only: the scripted
    :class:`~gats_rl.envs.pong_objects.PongTracker`, which moves toward the ball read
    from the frame, with probability ``eps`` of a random action, default 0.1), or a DQN
    run directory, whose greedy Q network and config the caller loads and passes as
    ``dqn`` (:func:`gats_rl.value.load_dqn_policy`; ``data`` stays below ``value``),
    with probability ``eps`` of a random action (default: the run's ``eval.eps``). With a DQN, the env settings (action set, frame skip, ...) come
    from the DQN's config so that its actions mean the same; ``mode``/``difficulty``
    still override them (the paper's domain transfer collects Mode 1 / Difficulty 1
    frames with a DQN trained on the defaults).

    Writes ``out_dir/buffer/`` (a ``LazyMemmapStorage`` dumped with TorchRL's
    checkpointer: entries ``"pixels"`` uint8 ``[4, 84, 84]``, ``"action"`` int64,
    ``("next", "pixels_newest")`` ``[1, 84, 84]`` (see ``CompactNextFrames``),
    ``("next", "reward"|"reward_raw"|"done"|"terminated"|"truncated")`` and
    ``("collector", "traj_ids")``) in time order, and ``out_dir/metadata.json``.
    Returns the metadata dict.
    """
    from gats_rl.envs import make_atari_env

    frames = int(frames)
    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; choose a new folder for the collected frames")
    atari = dict(atari or {})
    q = None
    if policy == "tracker" and str(game).lower() != "pong":
        raise ValueError(f"the tracker policy reads Pong's ball and paddle from the frames; it cannot play {game!r}")
    if policy not in ("random", "tracker"):
        if dqn is None:
            raise ValueError(f"policy {policy!r} is neither 'random' nor 'tracker': for a DQN run directory pass its "
                             f"(q, config) as dqn=gats_rl.value.load_dqn_policy({str(policy)!r})")
        q, dqn_cfg = dqn
        if dqn_cfg["env"]["name"].lower() != str(game).lower():
            raise ValueError(f"the DQN in {policy!r} was trained on {dqn_cfg['env']['name']!r}, not {game!r}")
        atari = {**(dqn_cfg["env"].get("atari") or {}), **atari}
        if eps is None:
            eps = float((dqn_cfg.get("eval") or {}).get("eps", 0.05))
    for key in ("mode", "difficulty"):  # the arguments win over the DQN's config
        atari.pop(key, None)
    env = make_atari_env(game, mode=mode, difficulty=difficulty, num_envs=1, **atari)
    env.set_seed(seed)
    torch.manual_seed(seed)
    if policy == "tracker":
        from gats_rl.envs.pong_objects import PongTracker

        names = list(env.action_names)
        missing = [n for n in ("NOOP", "RIGHT", "LEFT") if n not in names]
        if missing:
            raise ValueError(f"the tracker policy needs Pong's actions NOOP, RIGHT (up) and LEFT (down); the action "
                             f"set has {names}")
        eps = 0.1 if eps is None else float(eps)  # recorded in metadata.json as used
        actor = PongTracker(len(names), eps=eps, up=names.index("RIGHT"),
                            down=names.index("LEFT"), stay=names.index("NOOP"), seed=seed)
    elif q is None:
        actor = RandomPolicy(env.action_spec)
    else:
        from tensordict.nn import TensorDictSequential
        from torchrl.modules import EGreedyModule

        actor = TensorDictSequential(q, EGreedyModule(env.action_spec, eps_init=float(eps), eps_end=float(eps),
                                                      annealing_num_steps=1))
    out.mkdir(parents=True, exist_ok=True)
    # The storage lives where it is dumped, so dumps() only refreshes it in place and
    # load_frame_buffer() maps it back without a copy.
    buffer = make_replay_buffer(frames, 1, storage="memmap", scratch_dir=out / BUFFER_DIR / "storage",
                                pixel_key="pixels")
    fpb = min(int(frames_per_batch), frames)
    # One env: the collector's [1, T] batches are one contiguous stretch of time, which
    # the sequence sampler relies on. Random (not greedy) exploration type so the
    # epsilon of the DQN actor applies. Each batch is copied into the buffer before the
    # next, so the collector may hand out its own batch buffer (``return_same_td``).
    collector = Collector(env, actor, frames_per_batch=fpb, total_frames=-(-frames // fpb) * fpb,
                          storing_device="cpu", auto_register_policy_transforms=False, return_same_td=True)
    bar = tqdm(total=frames, unit="frame", desc=f"collect {game}", disable=not progress, dynamic_ncols=True,
               mininterval=0.1 if sys.stderr.isatty() else 30.0)
    stored = episodes = 0
    returns: list[float] = []
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for data in collector:
                data = data.reshape(-1)[: frames - stored]
                done = data["next", "done"].reshape(-1)
                returns += data["next", "episode_reward_raw"].reshape(-1)[done].tolist()
                episodes += int(done.sum())
                buffer.extend(data.select(*STORED_KEYS, strict=False))
                stored += data.numel()
                bar.update(data.numel())
                if stored >= frames:
                    break
    finally:
        bar.close()
        collector.shutdown()
    save_buffer(buffer, out / BUFFER_DIR)
    meta = {
        "game": str(game), "mode": mode, "difficulty": difficulty, "frames": stored, "episodes": episodes,
        "episode_returns_raw": returns, "policy": str(policy), "eps": eps, "seed": int(seed),
        "num_actions": int(env.num_actions), "action_names": list(env.action_names), "atari": atari,
    }
    env.close()
    with open(out / METADATA_FILE, "w") as f:
        json.dump(meta, f, indent=2)
    return meta


def _read_metadata(data_dir: Path) -> dict:
    """``metadata.json`` of a frames folder, checked for what the loaders rely on."""
    where = data_dir / METADATA_FILE
    try:
        with open(where) as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{where} is not readable JSON ({err})") from None
    need = {"frames": int, "num_actions": int, "action_names": list, "game": str}
    bad = [k for k, kind in need.items() if not isinstance(meta, dict) or not isinstance(meta.get(k), kind)
           or (kind is int and (isinstance(meta.get(k), bool) or meta.get(k) < 1))]
    if bad:
        raise ValueError(f"{where} is not a `gats-rl collect` metadata file: {bad} missing or of the wrong type "
                         f"(frames and num_actions are integers >= 1, action_names a list, game a string)")
    return meta


def _check_frame_files(data_dir: Path, meta: dict, what: str) -> None:
    """The frames' memmaps against ``metadata.json``: as many rows as its ``frames``, frames
    as uint8 and actions as int64, and every stored action below its ``num_actions`` (read
    through a read-only map). Raises ``ValueError``; nothing is written."""
    import numpy as np
    import torch

    storage = data_dir / BUFFER_DIR / "storage"
    if not storage.is_dir():
        raise ValueError(f"{what}: no {BUFFER_DIR}/storage folder; is it a `gats-rl collect` folder?")
    found = check_memmaps(storage, what, dtypes={"pixels": torch.uint8, "next/pixels_newest": torch.uint8,
                                                 "action": torch.int64})
    if "action" not in found:
        raise ValueError(f"{what}: its buffer stores no actions")
    shape, _, file = found["action"]
    if shape[0] != int(meta["frames"]):
        raise ValueError(f"{what}: its buffer has room for {shape[0]} transitions, metadata.json says "
                         f"frames: {meta['frames']}")
    actions = np.memmap(file, dtype=np.int64, mode="r", shape=tuple(shape))
    low, high = (int(actions.min()), int(actions.max())) if actions.size else (0, 0)
    del actions
    if low < 0 or high >= int(meta["num_actions"]):
        raise ValueError(f"{what}: it stores actions {low}..{high}, but metadata.json says num_actions: "
                         f"{meta['num_actions']} (actions 0..{int(meta['num_actions']) - 1})")
    return found


def _load_read_only(rb, buffer_dir: Path, found: dict, what: str) -> None:
    """Fills ``rb`` (a tensor storage) with the checked memmaps ``found`` mapped read-only
    (``numpy.memmap(mode="r")``): nothing is copied to RAM, and no write can reach the
    files. The writer's cursor and the length come from their JSON files."""
    import warnings

    import numpy as np
    from tensordict import TensorDict

    rows = next(iter(found.values()))[0][0]
    data = TensorDict(batch_size=[rows])
    for rel, (shape, dtype, file) in found.items():
        arr = np.memmap(file, dtype=torch.empty((), dtype=dtype).numpy().dtype, mode="r", shape=tuple(shape))
        with warnings.catch_warnings():  # (torch warns that the array is not writable: the point)
            warnings.simplefilter("ignore", UserWarning)
            data.set(tuple(rel.split("/")), torch.from_numpy(arr))
    try:
        length = json.loads((buffer_dir / "storage" / "storage_metadata.json").read_text())["len"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{what}: storage_metadata.json is not a saved storage's metadata ({err})") from None
    if not isinstance(length, int) or not 0 <= length <= rows:
        raise ValueError(f"{what}: storage_metadata.json says len {length!r}, for {rows} rows")
    storage = rb._storage  # (TorchRL's storage; its loader would map the files read-write)
    storage._storage, storage.initialized = data, True
    storage._len = length
    if (buffer_dir / "writer").exists():
        rb._writer.loads(buffer_dir / "writer")


def load_frame_buffer(data_dir: str | Path, batch_size: int = 1):
    """Reopens what :func:`collect_frames` wrote: ``(replay_buffer, metadata)``.

    The buffer's storage is memory-mapped in place, read-only (nothing is copied to RAM,
    and nothing can write to the folder), and its ``CompactNextFrames`` transform rebuilds
    ``("next", "pixels")`` on sampling.
    """
    data_dir = _resolve_dir(data_dir, "data folder")
    meta = _read_metadata(data_dir)
    rb = make_replay_buffer(int(meta["frames"]), batch_size, storage="tensor", pixel_key="pixels")
    # Plain data only: memmaps and JSON, checked before anything is read; then every memmap
    # against its metadata and the folder's; then mapped read-only (an input is never
    # written: TorchRL's own loader maps the files read-write).
    what = f"the frames in data folder {str(data_dir)!r}"
    check_plain_data(data_dir / BUFFER_DIR, what)
    found = _check_frame_files(data_dir, meta, what)
    _load_read_only(rb, data_dir / BUFFER_DIR, found, what)
    if len(rb) != int(meta["frames"]):
        raise ValueError(f"{data_dir}: the buffer holds {len(rb)} transitions, metadata says {meta['frames']}")
    return rb, meta


