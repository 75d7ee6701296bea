"""Training and evaluating the GATS world model (GDM + reward predictor) offline, from
frames collected to disk.

The functions here back the ``gats-rl collect`` and ``gats-rl gdm train|eval|rollouts``
commands (see ``docs/gdm.md``):

* :func:`collect_frames` fills an on-disk TorchRL replay buffer (``LazyMemmapStorage``)
  with one env's transitions in time order, episode ends kept in ``("next", "done")``,
  so :func:`~gats_rl.trainers.samplers.sample_sequences` can cut windows that never
  cross an episode; :func:`load_frame_buffer` reopens it without copying.
* :class:`GDMTrainer` trains the GDM (:class:`~gats_rl.objectives.GDMLoss`) and the RP
  (:class:`~gats_rl.objectives.RewardPredictorLoss`) on sequences sampled from such a
  buffer, with CSV logs, image grids, atomic checkpoints, resume, and a divergence
  guard that rolls back to the last good state.
* :func:`evaluate_gdm` and :func:`plot_rollouts` evaluate a trained run on held-out data.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from gats_rl.envs.world_model import GATSWorldModelEnv
from gats_rl.models.gdm import (
    REWARD_CLASSES,
    GDMCritic,
    GDMGenerator,
    RewardPredictor,
    frames_from_gdm,
    frames_to_gdm,
    gdm_rollout,
    make_gdm_generator_module,
    make_reward_predictor_module,
)
from gats_rl.objectives.gdm import (
    GDMLoss,
    RewardPredictorLoss,
    make_gdm_optimizers,
    make_reward_predictor_optimizer,
    reward_metrics,
)
from gats_rl.trainers.checkpoint import (
    atomic_save,
    check_config_compatible,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from gats_rl.trainers.replay import make_replay_buffer
from gats_rl.trainers.samplers import gdm_batch_from_sequences, sample_sequences

__all__ = [
    "WorldModelLearner",
    "plot_training_curves",
    "read_scalar_csv",
    "autocast_context",
    "collect_frames",
    "load_frame_buffer",
    "load_dqn_policy",
    "GDMTrainer",
    "GDMDivergenceError",
    "train_gdm",
    "build_world_model",
    "load_world_model",
    "evaluate_gdm",
    "plot_rollouts",
    "rollout_grid_size",
]

#: Entries of a collected transition that are kept on disk (the rest are logging aids).
STORED_KEYS = ("pixels", "action", ("next", "pixels"), ("next", "reward"), ("next", "reward_raw"),
               ("next", "done"), ("next", "terminated"), ("next", "truncated"), ("collector", "traj_ids"))

#: Settings that may change between a GDM checkpoint and its resumed run.
RESUMABLE_CHANGES = ("train.iterations", "logging", "checkpoint", "guard", "device")
#: Settings added after the first checkpoints were written, and what their absence means.
ADDED_SETTINGS = {"model.generator_final_skip": False, "train.autocast": None}

METADATA_FILE = "metadata.json"
BUFFER_DIR = "buffer"


class GDMDivergenceError(RuntimeError):
    """Raised when training diverged more often than ``guard.max_rollbacks`` allows."""


def _resolve_dir(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not (path / METADATA_FILE).exists() or not (path / BUFFER_DIR).is_dir():
        raise ValueError(f"{what} {str(path)!r} holds no collected frames (expected {METADATA_FILE} and "
                         f"{BUFFER_DIR}/ written by `gats-rl collect`)")
    return path


# =========================================================================== collect
def load_dqn_policy(dqn_run: str | Path, env=None):
    """The greedy Q network of a :class:`~gats_rl.trainers.dqn.DQNTrainer` run directory.

    Reads ``dqn_run/config.yaml`` and ``dqn_run/checkpoint.pt`` and loads the online
    (not target) value network of the saved ``DQNLoss`` state into a fresh
    ``make_q_network``. Returns ``(q_actor, cfg)``; ``q_actor`` reads ``"pixels"`` and
    writes ``"action"``, ``"action_value"``, ``"chosen_action_value"``.
    """
    import yaml

    from gats_rl.trainers.dqn import make_env, make_q_network

    run = Path(dqn_run)
    if not (run / "config.yaml").exists() or not (run / "checkpoint.pt").exists():
        raise ValueError(f"DQN run {str(run)!r} lacks config.yaml and checkpoint.pt (a `gats-rl dqn` run dir)")
    with open(run / "config.yaml") as f:
        cfg = yaml.safe_load(f)
    close = env is None
    if env is None:
        env = make_env(cfg, num_envs=1)
    q = make_q_network(cfg, env)
    if close:
        env.close()
    state = load_checkpoint(run / "checkpoint.pt")["loss"]
    prefix = "value_network_params."  # DQNLoss keeps the online net's params under this name
    q.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
    q.eval()
    return q, cfg


def collect_frames(
    game: str,
    frames: int,
    out_dir: str | Path,
    *,
    mode: int | None = None,
    difficulty: int | None = None,
    policy: str = "random",
    eps: float | None = None,
    seed: int = 0,
    atari: dict | None = None,
    frames_per_batch: int = 1000,
    progress: bool = True,
) -> dict:
    """Plays ``frames`` env steps of one Atari env and stores them under ``out_dir``.

    ``policy`` is ``"random"`` (uniform actions) or a DQN run directory (its greedy Q
    network, with probability ``eps`` of a random action; default: the run's
    ``eval.eps``). With a DQN, the env settings (action set, frame skip, ...) come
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
    if policy != "random":
        q, dqn_cfg = load_dqn_policy(policy)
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
    if q is None:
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
    # epsilon of the DQN actor applies.
    collector = Collector(env, actor, frames_per_batch=fpb, total_frames=-(-frames // fpb) * fpb,
                          storing_device="cpu", auto_register_policy_transforms=False)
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
    buffer.dumps(out / BUFFER_DIR)
    meta = {
        "game": str(game), "mode": mode, "difficulty": difficulty, "frames": stored, "episodes": episodes,
        "episode_returns_raw": returns, "policy": str(policy), "eps": eps, "seed": int(seed),
        "num_actions": int(env.num_actions), "action_names": list(env.action_names), "atari": atari,
    }
    env.close()
    with open(out / METADATA_FILE, "w") as f:
        json.dump(meta, f, indent=2)
    return meta


def load_frame_buffer(data_dir: str | Path, batch_size: int = 1):
    """Reopens what :func:`collect_frames` wrote: ``(replay_buffer, metadata)``.

    The buffer's storage is memory-mapped in place (nothing is copied to RAM) and its
    ``CompactNextFrames`` transform rebuilds ``("next", "pixels")`` on sampling.
    """
    data_dir = _resolve_dir(data_dir, "data folder")
    with open(data_dir / METADATA_FILE) as f:
        meta = json.load(f)
    rb = make_replay_buffer(int(meta["frames"]), batch_size, storage="memmap",
                            scratch_dir=data_dir / BUFFER_DIR / "storage", pixel_key="pixels")
    rb.loads(data_dir / BUFFER_DIR)
    if len(rb) != int(meta["frames"]):
        raise ValueError(f"{data_dir}: the buffer holds {len(rb)} transitions, metadata says {meta['frames']}")
    return rb, meta


# ====================================================================== world model
def build_world_model(cfg: dict, num_actions: int) -> tuple[GDMGenerator, GDMCritic, RewardPredictor]:
    """The generator, critic and RP described by ``cfg["model"]`` (see ``gdm_pong.yaml``)."""
    m = cfg["model"]
    gen = GDMGenerator(num_actions, noise_dim=int(m["noise_dim"]), action_seq_len=int(m["action_seq_len"]),
                       channels=tuple(m["generator_channels"]), final_skip=bool(m.get("generator_final_skip", False)))
    critic = GDMCritic(num_actions, action_seq_len=int(m["action_seq_len"]), channels=tuple(m["critic_channels"]),
                       hidden=tuple(m["critic_hidden"]), n_power_iterations=int(m["critic_power_iterations"]))
    rp = RewardPredictor(num_actions, num_cells=tuple(m["rp_num_cells"]), hidden=tuple(m["rp_hidden"]))
    return gen, critic, rp


def load_world_model(run_dir: str | Path):
    """``(generator, critic, rp, checkpoint)`` of a :class:`GDMTrainer` run, in eval mode."""
    run = Path(run_dir)
    path = run / "checkpoint.pt"
    if not path.exists():
        raise ValueError(f"{str(run)!r} holds no checkpoint.pt (a `gats-rl gdm train` run dir)")
    state = load_checkpoint(path)
    gen, critic, rp = build_world_model(state["config"], int(state["data"]["num_actions"]))
    gen.load_state_dict(state["generator"])
    critic.load_state_dict(state["critic"])
    rp.load_state_dict(state["reward_predictor"])
    for net in (gen, critic, rp):
        net.eval()
    return gen, critic, rp, state


# ========================================================================= trainer
class GDMTrainer:
    """Trains the GDM and the RP on sequences from a :func:`collect_frames` folder.

    Each iteration samples ``train.batch_size`` windows of ``loss.rollout_steps +
    action_seq_len - 1`` consecutive transitions (``sampler.type``: ``recency``, the
    paper's "more weight on recent samples", or ``uniform``), builds the
    :class:`~gats_rl.objectives.GDMLoss` layout (``"pixels_seq"``, ``"action_seq"``)
    with :func:`gdm_batch_from_sequences`, and steps Adam (generator), SGD (critic)
    and Adam (RP, on the windows' transitions: ``"pixels"``, ``"action"``,
    ``("next", "pixels")``, ``("next", "reward")``).

    Writes under ``run_dir``: ``config.yaml``, ``run.json`` (data folders),
    ``logs/scalars/{train,test,guard}/*.csv`` (torchrl CSV logger), ``images/iter_*.png``
    (real row over generated row for a fixed batch of test sequences),
    ``checkpoint.pt`` (atomic; loads with ``weights_only=True``) and ``summary.json``.

    Divergence guard: an iteration whose losses are not finite, or whose
    ``|wasserstein|`` or ``|loss_critic|`` exceeds ``guard.max_abs_wasserstein`` /
    ``guard.max_abs_critic_loss``, is not applied; models, optimisers and the
    iteration count go back to the last good state (taken at every checkpoint and at
    the start, kept in memory), the learning rates are multiplied by
    ``guard.lr_factor``, and the event is printed and logged (``guard/rollback``).
    After ``guard.max_rollbacks`` rollbacks, :class:`GDMDivergenceError` is raised.
    The RNG is not rolled back, so the retry sees other batches and noise.
    """

    def __init__(self, cfg: dict, run_dir: str | Path, data_dir: str | Path | None = None,
                 test_data_dir: str | Path | None = None, *, resume: bool = False,
                 loss_hook: Callable[[int, TensorDict], None] | None = None):
        import yaml

        self.cfg = copy.deepcopy(cfg)
        self.run_dir = Path(run_dir)
        self.loss_hook = loss_hook
        ckpt = self.run_dir / "checkpoint.pt"
        if resume and not ckpt.exists():
            raise ValueError(f"--resume: {self.run_dir} holds no checkpoint.pt")
        if not resume and ckpt.exists():
            raise FileExistsError(f"{self.run_dir} already holds a checkpoint; resume it or choose another run dir")
        state = load_checkpoint(ckpt) if resume else None
        if state is not None:
            check_config_compatible(state["config"], self.cfg, mutable=RESUMABLE_CHANGES, added=ADDED_SETTINGS)
            data_dir = data_dir or state["data"]["train"]
            test_data_dir = test_data_dir or state["data"]["test"]
        if data_dir is None:
            raise ValueError("no training data: pass --data DIR (a `gats-rl collect` folder)")
        self.data_dir = Path(data_dir)
        self.test_data_dir = Path(test_data_dir) if test_data_dir else None
        self.buffer, self.meta = load_frame_buffer(self.data_dir)
        if self.test_data_dir is not None:
            self.test_buffer, test_meta = load_frame_buffer(self.test_data_dir)
            if test_meta["num_actions"] != self.meta["num_actions"]:
                raise ValueError(f"test data has {test_meta['num_actions']} actions, training data "
                                 f"{self.meta['num_actions']}")
        else:
            self.test_buffer = self.buffer
        seed = int(cfg.get("seed", 0))
        torch.manual_seed(seed)
        np.random.seed(seed)
        self.num_actions = int(self.meta["num_actions"])
        # Networks, losses and optimisers are built as for the online GATS loop.
        self.device = torch.device(self.cfg.get("device") or "cpu")
        parts = WorldModelLearner({**self.cfg, "batch_size": int(self.cfg["train"]["batch_size"]),
                                   "autocast": self.cfg["train"].get("autocast")}, self.num_actions,
                                  device=self.device)
        self.autocast = parts.autocast
        self.generator, self.critic, self.rp = parts.generator, parts.critic, parts.rp
        self.gdm_loss, self.rp_loss = parts.gdm_loss, parts.rp_loss
        self.opt_g, self.opt_c, self.opt_rp = parts.opt_g, parts.opt_c, parts.opt_rp
        o = self.cfg["optim"]
        self._base_lrs = [float(o[k]["lr"]) for k in ("generator", "critic", "reward_predictor")]
        self.history = int(self.cfg["model"]["action_seq_len"]) - 1
        self.seq_len = self.gdm_loss.rollout_steps + self.history
        self.counters = {"iteration": 0, "rollbacks": 0, "lr_scale": 1.0, "wall_time": 0.0,
                         "last_good_iteration": 0}
        self._logger = None
        # The fixed test batch: same windows at every image/test log, and on resume.
        g = torch.Generator().manual_seed(seed + 1)
        n_test = int(self.cfg["logging"]["test_sequences"])
        self.test_batch = sample_sequences(self.test_buffer, n_test, self.seq_len, generator=g).to(self.device)
        self.test_noise = torch.randn(n_test, self.gdm_loss.rollout_steps, self.generator.noise_dim,
                                      generator=g).to(self.device)
        if state is not None:
            self._load_state(state)
            set_rng_state(state["rng"])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / "config.yaml", "w") as f:
            yaml.safe_dump(self.cfg, f, sort_keys=False)
        with open(self.run_dir / "run.json", "w") as f:
            json.dump(self._data_info(), f, indent=2)
        self._good = self._snapshot()

    # ------------------------------------------------------------------ state
    def _data_info(self) -> dict:
        return {"train": str(self.data_dir), "test": str(self.test_data_dir) if self.test_data_dir else None,
                "num_actions": self.num_actions, "action_names": list(self.meta["action_names"]),
                "game": self.meta["game"], "mode": self.meta["mode"], "difficulty": self.meta["difficulty"]}

    def _nets_and_optims(self) -> dict:
        return {"generator": self.generator, "critic": self.critic, "reward_predictor": self.rp,
                "opt_generator": self.opt_g, "opt_critic": self.opt_c, "opt_reward_predictor": self.opt_rp}

    def _snapshot(self) -> dict:
        """A deep copy of everything a rollback restores."""
        snap = {k: copy.deepcopy(v.state_dict()) for k, v in self._nets_and_optims().items()}
        snap["iteration"] = self.counters["iteration"]
        return snap

    def _restore(self, snap: dict) -> None:
        for k, v in self._nets_and_optims().items():
            v.load_state_dict(copy.deepcopy(snap[k]))
        self.counters["iteration"] = snap["iteration"]

    def state_dict(self) -> dict:
        return {"config": self.cfg, "data": self._data_info(), "counters": dict(self.counters), "rng": rng_state(),
                **{k: v.state_dict() for k, v in self._nets_and_optims().items()}}

    def _load_state(self, state: dict) -> None:
        for k, v in self._nets_and_optims().items():
            v.load_state_dict(state[k])
        self.counters.update(state["counters"])

    def save(self) -> None:
        atomic_save(self.state_dict(), self.run_dir / "checkpoint.pt")

    # ------------------------------------------------------------------ logging
    @property
    def logger(self):
        if self._logger is None:
            backend = self.cfg["logging"].get("backend", "csv")
            self._logger = get_logger(backend, logger_name=str(self.run_dir), experiment_name="logs") \
                if backend else None
        return self._logger

    def _log(self, values: dict, step: int) -> None:
        if self.logger is not None:
            for name, value in values.items():
                self.logger.log_scalar(name, float(value), step=step)

    def _say(self, msg: str, bar=None) -> None:
        (bar.write if bar is not None else print)(msg)
        with open(self.run_dir / "events.log", "a") as f:
            f.write(msg + "\n")

    # ------------------------------------------------------------------ one step
    def _sample(self) -> tuple[TensorDict, TensorDict]:
        s = self.cfg["sampler"]
        kind = s.get("type", "recency")
        if kind not in ("recency", "uniform"):
            raise ValueError(f"sampler.type must be 'recency' or 'uniform', got {kind!r}")
        rec = kind == "recency"
        seqs = sample_sequences(self.buffer, int(self.cfg["train"]["batch_size"]), self.seq_len,
                                half_life=s.get("half_life") if rec else None,
                                power=s.get("power") if rec else None,
                                uniform_mix=float(s.get("uniform_mix", 0.0)) if rec else 0.0).to(self.device)
        return seqs, gdm_batch_from_sequences(seqs, history=self.history)

    def _rp_batch(self, seqs: TensorDict) -> TensorDict:
        which = self.cfg["train"].get("rp_transitions", "all")
        tr = seqs[:, self.history:]
        if which == "first":
            tr = tr[:, :1]
        elif which != "all":
            raise ValueError(f"train.rp_transitions must be 'all' or 'first', got {which!r}")
        return tr.reshape(-1)

    def _check(self, out: TensorDict, rp_out: TensorDict) -> str | None:
        """Why this iteration's losses count as divergence, or None."""
        g = self.cfg["guard"]
        for key in ("loss_generator", "loss_critic", "wasserstein"):
            if not torch.isfinite(out[key]).all():
                return f"{key} is {float(out[key].detach())}"
        if not torch.isfinite(rp_out["loss_reward"]):
            return f"loss_reward is {float(rp_out['loss_reward'])}"
        w, c = abs(float(out["wasserstein"].detach())), abs(float(out["loss_critic"].detach()))
        if g.get("max_abs_wasserstein") is not None and w > float(g["max_abs_wasserstein"]):
            return f"|wasserstein| = {w:.4g} > guard.max_abs_wasserstein = {g['max_abs_wasserstein']}"
        if g.get("max_abs_critic_loss") is not None and c > float(g["max_abs_critic_loss"]):
            return f"|loss_critic| = {c:.4g} > guard.max_abs_critic_loss = {g['max_abs_critic_loss']}"
        return None

    def train_step(self) -> tuple[TensorDict, TensorDict, str | None]:
        """One iteration; returns ``(gdm_out, rp_out, divergence_reason)``. Nothing is
        stepped when ``divergence_reason`` is not None."""
        for net in (self.generator, self.critic, self.rp):
            net.train()
        seqs, batch = self._sample()
        with autocast_context(self.autocast, self.device):
            out = self.gdm_loss(batch)
            rp_out = self.rp_loss(self._rp_batch(seqs))
        if self.loss_hook is not None:
            self.loss_hook(self.counters["iteration"], out)
        reason = self._check(out, rp_out)
        if reason is not None:
            return out.detach(), rp_out.detach(), reason
        for opt in (self.opt_g, self.opt_c, self.opt_rp):
            opt.zero_grad(set_to_none=True)
        # Both GDM terms in one backward: GDMLoss routes each one to its own network.
        (out["loss_generator"] + out["loss_critic"] + rp_out["loss_reward"]).backward()
        for opt in (self.opt_g, self.opt_c, self.opt_rp):
            opt.step()
        return out.detach(), rp_out.detach(), None

    def _rollback(self, reason: str, bar=None) -> None:
        it = self.counters["iteration"]
        self.counters["rollbacks"] += 1
        n, limit = self.counters["rollbacks"], int(self.cfg["guard"]["max_rollbacks"])
        self._restore(self._good)
        self.counters["lr_scale"] *= float(self.cfg["guard"].get("lr_factor", 1.0))
        self._apply_lr_scale()
        self._log({"guard/rollback": n, "guard/diverged_at": it}, it)
        good = self._good["iteration"]
        where = f"the last good checkpoint (iteration {good})" if good else "the initial state (iteration 0)"
        msg = f"divergence at iteration {it}: {reason}; rolled back to {where}, rollback {n}/{limit}"
        self._say(msg, bar)
        if n > limit:
            self.save_if_any()
            raise GDMDivergenceError(f"training diverged {n} times (guard.max_rollbacks = {limit}); last: {reason}. "
                                     f"The last good state (iteration {self._good['iteration']}) is in "
                                     f"{self.run_dir / 'checkpoint.pt'}. Lower the learning rates or raise the "
                                     f"guard thresholds.")

    def _apply_lr_scale(self) -> None:
        # From the configured rates, not the restored ones: a snapshot may predate
        # earlier rollbacks.
        for opt, base in zip((self.opt_g, self.opt_c, self.opt_rp), self._base_lrs):
            for group in opt.param_groups:
                group["lr"] = base * self.counters["lr_scale"]

    def save_if_any(self) -> None:
        """Writes the last good state as the checkpoint (models as they were then)."""
        cur = self._snapshot()
        self._restore(self._good)
        self.save()
        self._restore(cur)

    # ------------------------------------------------------------------ test / images
    @torch.no_grad()
    def test_metrics(self) -> dict:
        """L1/L2 of a ``k``-step rollout (eval mode, fixed noise) on the fixed test batch,
        the copy-last-frame L2, and the RP's mistakes per 1000 on its transitions."""
        self.generator.eval(), self.rp.eval()
        batch = gdm_batch_from_sequences(self.test_batch, history=self.history)
        fake, target, last = self._rollout_test(batch)
        rp = self.rp_loss(self._rp_batch(self.test_batch))
        return {"test/l1": (fake - target).abs().mean(), "test/l2": (fake - target).pow(2).mean(),
                "test/l1_copy_last": (last - target).abs().mean(), "test/l2_copy_last": (last - target).pow(2).mean(),
                "test/rp_mistakes_per_1000": rp["mistakes_per_1000"]}

    def _rollout_test(self, batch):
        nf, k = self.generator.frames, self.gdm_loss.rollout_steps
        frames = frames_to_gdm(batch["pixels_seq"])
        acts = batch["action_seq"]
        past = acts[:, :self.history] if self.history else None
        fake = gdm_rollout(self.generator, frames[:, :nf], acts[:, self.history:self.history + k],
                           noise=self.test_noise, past_actions=past)
        return fake, frames[:, nf:nf + k], frames[:, nf - 1:nf]

    @torch.no_grad()
    def write_images(self) -> Path:
        self.generator.eval()
        batch = gdm_batch_from_sequences(self.test_batch, history=self.history)
        fake, target, _ = self._rollout_test(batch)
        n = min(int(self.cfg["logging"]["image_sequences"]), fake.shape[0])
        path = self.run_dir / "images" / f"iter_{self.counters['iteration']:07d}.png"
        _real_fake_grid(frames_from_gdm(target[:n]).cpu(), frames_from_gdm(fake[:n]).cpu(), path,
                        title=f"iteration {self.counters['iteration']}: real (top) / generated (bottom)")
        return path

    # ------------------------------------------------------------------ loop
    def train(self) -> dict:
        cfg = self.cfg
        total = int(cfg["train"]["iterations"])
        lg = cfg["logging"]
        log_every, img_every = int(lg["log_interval"]), int(lg["image_interval"] or 0)
        ckpt_every = int(cfg["checkpoint"]["interval"] or 0)
        bar = tqdm(total=total, initial=self.counters["iteration"], unit="it", desc="gdm", dynamic_ncols=True,
                   disable=not lg.get("progress", True), mininterval=0.1 if sys.stderr.isatty() else 30.0)
        acc: dict[str, list[float]] = {}
        t0, wall0 = time.time(), self.counters["wall_time"]
        try:
            while self.counters["iteration"] < total:
                t_it = time.time()
                out, rp_out, reason = self.train_step()
                if reason is not None:
                    self._rollback(reason, bar)
                    bar.n = self.counters["iteration"]
                    bar.refresh()
                    acc.clear()
                    continue
                self.counters["iteration"] += 1
                it = self.counters["iteration"]
                for key in ("loss_generator", "loss_critic", "l1", "l2", "wasserstein", "l2_copy_last"):
                    acc.setdefault(f"train/{key}", []).append(float(out[key]))
                acc.setdefault("train/loss_reward", []).append(float(rp_out["loss_reward"]))
                acc.setdefault("train/rp_mistakes_per_1000", []).append(float(rp_out["mistakes_per_1000"]))
                acc.setdefault("time/iteration_s", []).append(time.time() - t_it)
                self.counters["wall_time"] = wall0 + time.time() - t0
                bar.update(1)
                if it % log_every == 0 or it == total:
                    values = {k: float(np.mean(v)) for k, v in acc.items()}
                    acc.clear()
                    values.update({k: float(v) for k, v in self.test_metrics().items()})
                    self._log(values, it)
                    bar.set_postfix(l2=f"{values['train/l2']:.4f}", test_l2=f"{values['test/l2']:.4f}",
                                    w=f"{values['train/wasserstein']:.3g}", refresh=False)
                if img_every and (it % img_every == 0 or it == total):
                    self.write_images()
                if (ckpt_every and it % ckpt_every == 0) or it == total:
                    if self.cfg["logging"].get("backend", "csv") == "csv":
                        plot_training_curves(self.run_dir)
                    self.save()
                    self._good = self._snapshot()
                    self.counters["last_good_iteration"] = it
        finally:
            bar.close()
        summary = self.summary()
        with open(self.run_dir / "summary.json", "w") as f:
            json.dump(summary, f, indent=2)
        return summary

    def summary(self) -> dict:
        return {**self.counters, "run_dir": str(self.run_dir), "data": str(self.data_dir),
                "test_data": str(self.test_data_dir) if self.test_data_dir else None}


def train_gdm(cfg: dict, run_dir: str | Path, data_dir=None, test_data_dir=None, *, resume: bool = False,
              **kwargs) -> dict:
    """Builds a :class:`GDMTrainer` and trains it; returns its summary."""
    return GDMTrainer(cfg, run_dir, data_dir, test_data_dir, resume=resume, **kwargs).train()


# ====================================================================== plotting
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_scalar_csv(run_dir: str | Path, name: str) -> tuple[list[int], list[float]]:
    """``(steps, values)`` of scalar ``name`` (e.g. ``"test/l2"``) from a run's torchrl CSV
    logs (``RUN/logs/scalars/NAME.csv``, rows ``step,value``), sorted by step, one value
    per step (the last logged); empty lists if absent."""
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    by_step: dict[int, float] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) == 2 and parts[0].lstrip("-").isdigit():
                # after a rollback or resume a step is logged again: the last row wins
                by_step[int(parts[0])] = float(parts[1])
    steps = sorted(by_step)
    return steps, [by_step[k] for k in steps]


def plot_training_curves(run_dir: str | Path, out: str | Path | None = None) -> Path | None:
    """``RUN/curves.png`` from a :class:`GDMTrainer` run's CSV logs: train and test L1/L2
    of the rollout against the copy-last-frame baseline (log scale), the Wasserstein
    estimate, and the RP's mistakes per 1,000 transitions, against the iteration.
    Returns the path, or None when the run has no CSV logs yet."""
    run = Path(run_dir)
    if not read_scalar_csv(run, "train/l2")[0]:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))
    for ax, metric in zip(axes[:2], ("l1", "l2")):
        for name, style, label in ((f"train/{metric}", "--", "train"), (f"test/{metric}", "-", "test"),
                                   (f"test/{metric}_copy_last", ":", "test, copy last frame")):
            steps, values = read_scalar_csv(run, name)
            if steps:
                ax.plot(steps, values, style, label=label)
        ax.set_yscale("log")
        ax.set_title(f"{metric.upper()} of the rollout (pixels in [-1, 1])", fontsize=9)
    # RP: train batches only (the fixed test windows hold too few reward events to count).
    for ax, name, title in ((axes[2], "wasserstein", "Wasserstein estimate D(real) - D(fake)"),
                            (axes[3], "rp_mistakes_per_1000", "RP mistakes per 1,000 transitions")):
        for split in ("train",):
            steps, values = read_scalar_csv(run, f"{split}/{name}")
            if steps:
                ax.plot(steps, values, "-" if split == "test" else "--", label=split)
        ax.set_title(title, fontsize=9)
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(out) if out is not None else run / "curves.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _real_fake_grid(real: torch.Tensor, fake: torch.Tensor, path: Path, title: str = "") -> None:
    """``real``/``fake`` uint8 ``[N, k, H, W]`` -> PNG with, per sequence, the real row
    over the generated row, columns = rollout steps."""
    plt = _plt()
    n, k = real.shape[:2]
    fig, axes = plt.subplots(2 * n, k, figsize=(1.3 * k, 1.35 * 2 * n), squeeze=False)
    for i in range(n):
        for t in range(k):
            for r, img in ((0, real), (1, fake)):
                ax = axes[2 * i + r, t]
                ax.imshow(img[i, t].numpy(), cmap="gray", vmin=0, vmax=255)
                ax.set_xticks([]), ax.set_yticks([])
                if i == 0 and r == 0:
                    ax.set_title(f"t+{t + 1}", fontsize=8)
            axes[2 * i, 0].set_ylabel("real", fontsize=7)
            axes[2 * i + 1, 0].set_ylabel("gen", fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ====================================================================== evaluation
def _q_values(q, frames_uint8: torch.Tensor) -> torch.Tensor:
    return q(TensorDict({"pixels": frames_uint8}, frames_uint8.shape[:1]))["action_value"]


@torch.no_grad()
def evaluate_gdm(run_dir: str | Path, data_dir: str | Path, *, dqn: str | Path | None = None, steps: int = 8,
                 sequences: int = 256, batch_size: int = 64, rp_transitions: int | None = None, seed: int = 0,
                 out_dir: str | Path | None = None) -> dict:
    """Evaluates a trained GDM + RP on held-out frames; writes ``eval.json`` and plots.

    * ``l1``/``l2`` per step ``t = 1..steps``: mean absolute/squared pixel error (in
      [-1, 1]) of the eval-mode generator rolled out on its own frames from the first
      4 frames of ``sequences`` held-out windows (uniform, seeded, no episode end
      inside), and the same for the copy-last-frame baseline (every future frame =
      the last real frame).
    * RP: confusion matrix (rows = true class of {-1, 0, 1}, columns = predicted),
      per-class recall and mistakes per 1000 transitions on real next frames, over the
      first ``rp_transitions`` transitions of ``data_dir`` (all by default).
    * with ``dqn`` (a ``gats-rl dqn`` run dir): per step, the relative deviation
      ``|Q(x̂) - Q(x)| / |Q(x)|`` over all actions, x̂ the stack holding the generated
      frames and x the real one (mean, median, and ``mean|dQ| / mean|Q|``), and the
      same for the copy-last baseline.

    Writes ``out_dir`` (default ``run_dir/eval``) ``/eval.json``, ``l1_l2.png``,
    ``confusion.png`` (+ ``q_deviation.png``). Returns the JSON dict.
    """
    gen, _, rp, state = load_world_model(run_dir)
    buffer, meta = load_frame_buffer(data_dir)
    if int(meta["num_actions"]) != gen.num_actions:
        raise ValueError(f"{data_dir} has {meta['num_actions']} actions; the GDM was trained with {gen.num_actions}")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    q = None
    if dqn is not None:
        q, _ = load_dqn_policy(dqn)
        n_q = _q_values(q, torch.zeros(1, gen.frames, 84, 84, dtype=torch.uint8)).shape[-1]
        if n_q != gen.num_actions:
            raise ValueError(f"the DQN has {n_q} actions, the data {gen.num_actions}")
    hist, nf = gen.action_seq_len - 1, gen.frames
    g = torch.Generator().manual_seed(seed)
    seqs = sample_sequences(buffer, int(sequences), steps + hist, generator=g)
    l1 = torch.zeros(steps, dtype=torch.float64)
    l2, b_l1, b_l2 = l1.clone(), l1.clone(), l1.clone()
    qd: dict[str, list] = {"gdm": [], "copy_last": [], "gdm_abs": [], "copy_abs": [], "q_abs": []}
    n = seqs.shape[0]
    for s in range(0, n, batch_size):
        part = gdm_batch_from_sequences(seqs[s:s + batch_size], history=hist)
        frames = frames_to_gdm(part["pixels_seq"])
        acts = part["action_seq"]
        noise = torch.randn(frames.shape[0], steps, gen.noise_dim, generator=g)
        fake = gdm_rollout(gen, frames[:, :nf], acts[:, hist:], noise=noise,
                           past_actions=acts[:, :hist] if hist else None)
        target = frames[:, nf:nf + steps]
        last = frames[:, nf - 1:nf].expand_as(target)
        l1 += (fake - target).abs().mean((2, 3)).sum(0).double()
        l2 += (fake - target).pow(2).mean((2, 3)).sum(0).double()
        b_l1 += (last - target).abs().mean((2, 3)).sum(0).double()
        b_l2 += (last - target).pow(2).mean((2, 3)).sum(0).double()
        if q is not None:
            real_u8 = part["pixels_seq"]
            fake_u8, last_u8 = frames_from_gdm(fake), frames_from_gdm(last)
            per = {"gdm": [], "copy_last": [], "gdm_abs": [], "copy_abs": [], "q_abs": []}
            for t in range(steps):
                x = real_u8[:, t + 1:t + 1 + nf]
                # The stack after t+1 steps: real frames before the rollout, then its outputs.
                xh = torch.cat([real_u8[:, t + 1:nf], fake_u8[:, max(0, t + 1 - nf):t + 1]], 1)
                xb = torch.cat([real_u8[:, t + 1:nf], last_u8[:, max(0, t + 1 - nf):t + 1]], 1)
                qx, qh, qb = _q_values(q, x), _q_values(q, xh), _q_values(q, xb)
                per["gdm"].append(((qh - qx).abs() / qx.abs().clamp_min(1e-8)).reshape(-1))
                per["copy_last"].append(((qb - qx).abs() / qx.abs().clamp_min(1e-8)).reshape(-1))
                per["gdm_abs"].append((qh - qx).abs().reshape(-1))
                per["copy_abs"].append((qb - qx).abs().reshape(-1))
                per["q_abs"].append(qx.abs().reshape(-1))
            for key, v in per.items():
                qd[key].append(torch.stack(v))
    result = {
        "run_dir": str(run_dir), "data": str(data_dir), "iteration": int(state["counters"]["iteration"]),
        "steps": steps, "sequences": n, "seed": seed,
        "l1": (l1 / n).tolist(), "l2": (l2 / n).tolist(),
        "copy_last_l1": (b_l1 / n).tolist(), "copy_last_l2": (b_l2 / n).tolist(),
    }
    if q is not None:
        cat = {k: torch.cat(v, 1) for k, v in qd.items()}  # [steps, N * A]
        result["q_relative_deviation"] = {
            "dqn": str(dqn),
            "gdm_mean": cat["gdm"].mean(1).tolist(), "gdm_median": cat["gdm"].median(1).values.tolist(),
            "gdm_ratio_of_means": (cat["gdm_abs"].mean(1) / cat["q_abs"].mean(1)).tolist(),
            "copy_last_mean": cat["copy_last"].mean(1).tolist(),
            "copy_last_median": cat["copy_last"].median(1).values.tolist(),
            "copy_last_ratio_of_means": (cat["copy_abs"].mean(1) / cat["q_abs"].mean(1)).tolist(),
        }
    # RP on real transitions, in storage order.
    total = len(buffer) if rp_transitions is None else min(int(rp_transitions), len(buffer))
    preds, targets = [], []
    for s in range(0, total, 256):
        td = buffer[torch.arange(s, min(s + 256, total))]
        preds.append(rp(td["pixels"], td["action"], td["next", "pixels"]).argmax(-1))
        targets.append(td["next", "reward"])
    m = reward_metrics(torch.cat(preds), torch.cat(targets))
    result["reward_predictor"] = {
        "transitions": total, "classes": list(REWARD_CLASSES), "confusion": m["confusion"].tolist(),
        "recall": [None if math.isnan(r) else r for r in m["recall"].tolist()],
        "mistakes_per_1000": float(m["mistakes_per_1000"]), "accuracy": float(m["accuracy"]),
    }
    with open(out_dir / "eval.json", "w") as f:
        json.dump(result, f, indent=2)
    _plot_eval(result, out_dir)
    return result


def _plot_eval(result: dict, out_dir: Path) -> None:
    plt = _plt()
    steps = np.arange(1, result["steps"] + 1)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key in zip(axes, ("l1", "l2")):
        ax.plot(steps, result[key], "o-", label="GDM")
        ax.plot(steps, result[f"copy_last_{key}"], "s--", label="copy last frame")
        ax.set_xlabel("rollout step")
        ax.set_ylabel(f"{key.upper()} (pixels in [-1, 1])")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"k-step rollout error on {result['sequences']} held-out sequences", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "l1_l2.png", dpi=110)
    plt.close(fig)

    conf = np.array(result["reward_predictor"]["confusion"])
    fig, ax = plt.subplots(figsize=(4, 3.6))
    ax.imshow(conf, cmap="Blues")
    labels = [f"{c:+g}" for c in REWARD_CLASSES]
    ax.set_xticks(range(3), labels), ax.set_yticks(range(3), labels)
    ax.set_xlabel("predicted reward"), ax.set_ylabel("true reward")
    for i in range(3):
        for j in range(3):
            ax.text(j, i, str(conf[i, j]), ha="center", va="center",
                    color="white" if conf[i, j] > conf.max() / 2 else "black")
    rp = result["reward_predictor"]
    ax.set_title(f"RP: {rp['mistakes_per_1000']:.2f} mistakes / 1000", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "confusion.png", dpi=110)
    plt.close(fig)

    if "q_relative_deviation" in result:
        qd = result["q_relative_deviation"]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot(steps, qd["gdm_ratio_of_means"], "o-", label="GDM: mean|dQ| / mean|Q|")
        ax.plot(steps, qd["gdm_median"], "^-", label="GDM: median |dQ|/|Q|")
        ax.plot(steps, qd["copy_last_ratio_of_means"], "s--", label="copy last: mean|dQ| / mean|Q|")
        ax.set_yscale("log")
        ax.set_xlabel("rollout step"), ax.set_ylabel("relative Q deviation")
        ax.grid(alpha=0.3), ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "q_deviation.png", dpi=110)
        plt.close(fig)


# ====================================================================== rollouts
#: Pixel layout of :func:`plot_rollouts` (at ``dpi=100``).
_CELL, _LABEL_W, _TITLE_H = 100, 60, 40


def rollout_grid_size(sequences: int, length: int) -> tuple[int, int]:
    """``(width, height)`` in pixels of the PNG :func:`plot_rollouts` writes: one
    100x100 cell per frame (start frame + ``length`` steps) and sequence, plus a 60 px
    label column and a 40 px title band."""
    return _LABEL_W + (length + 1) * _CELL, _TITLE_H + sequences * _CELL


@torch.no_grad()
def plot_rollouts(run_dir: str | Path, data_dir: str | Path, out: str | Path, *, sequences: int = 8,
                  length: int = 5, seed: int = 0) -> dict:
    """From one held-out state, ``sequences`` random action sequences of ``length``
    actions unrolled by the generator (eval mode), drawn as one PNG grid: rows =
    sequences, column 0 = the start frame, column ``t`` = the frame after ``t``
    actions, titled with the action taken. Size: :func:`rollout_grid_size`.
    Returns ``{"path", "actions", "action_names"}``.
    """
    gen, _, _, state = load_world_model(run_dir)
    buffer, meta = load_frame_buffer(data_dir)
    if int(meta["num_actions"]) != gen.num_actions:
        raise ValueError(f"{data_dir} has {meta['num_actions']} actions; the GDM was trained with {gen.num_actions}")
    if sequences < 1 or length < 1:
        raise ValueError("--sequences and --length must be >= 1")
    g = torch.Generator().manual_seed(seed)
    hist = gen.action_seq_len - 1
    start = sample_sequences(buffer, 1, hist + 1, generator=g)[0]
    stack = start["pixels"][hist].unsqueeze(0).expand(sequences, -1, -1, -1)
    actions = torch.randint(gen.num_actions, (sequences, length), generator=g)
    past = start["action"][:hist].unsqueeze(0).expand(sequences, -1) if hist else None
    noise = torch.randn(sequences, length, gen.noise_dim, generator=g)
    frames = frames_from_gdm(gdm_rollout(gen, stack, actions, noise=noise, past_actions=past))
    names = state["data"]["action_names"]

    plt = _plt()
    w, h = rollout_grid_size(sequences, length)
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    for i in range(sequences):
        for t in range(length + 1):
            x0 = (_LABEL_W + t * _CELL + 4) / w
            y0 = 1 - (_TITLE_H + (i + 1) * _CELL - 4) / h
            ax = fig.add_axes((x0, y0, (_CELL - 8) / w, (_CELL - 22) / h))
            img = stack[i, -1] if t == 0 else frames[i, t - 1]
            ax.imshow(img.numpy(), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title("start" if t == 0 else f"{t}: {names[int(actions[i, t - 1])]}", fontsize=6, pad=2)
        fig.text(4 / w, 1 - (_TITLE_H + (i + 0.5) * _CELL) / h, f"seq {i + 1}", fontsize=7, va="center")
    fig.text(0.5, 1 - 14 / h, f"GDM rollouts from one test state (iteration {state['counters']['iteration']})",
             ha="center", va="center", fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return {"path": str(out), "actions": actions.tolist(), "action_names": [names[i] for i in range(len(names))]}



# float16 is left out: without a GradScaler its gradients underflow.
AUTOCAST_DTYPES = ("bfloat16",)


def autocast_context(dtype: str | None, device: torch.device | str = "cpu"):
    """``torch.autocast`` in ``dtype`` (``"bfloat16"``) on ``device``'s
    type, or a no-op context for ``None``. On CPUs with AMX or AVX-512 BF16, bf16
    autocast halves a GDM training step (``docs/benchmarks.md``)."""
    if dtype is None:
        return contextlib.nullcontext()
    if dtype not in AUTOCAST_DTYPES:
        raise ValueError(f"autocast must be null or one of {AUTOCAST_DTYPES}, got {dtype!r}")
    return torch.autocast(torch.device(device).type, dtype=getattr(torch, dtype))


class WorldModelLearner:
    """GDM + critic + RP with their losses and optimisers, trained online from a live
    replay buffer (the GATS loop updates them every ``update_every`` decision steps).

    ``cfg`` has the ``model``, ``loss``, ``optim`` and ``sampler`` sections of
    ``gdm_pong.yaml`` plus ``batch_size`` and optionally ``autocast`` (``null`` or
    ``bfloat16``: the losses' forward runs under ``torch.autocast``). The buffer must
    hold one env's transitions in time order with ``("next", "done")`` (sequences never cross an episode end).
    :meth:`make_env` wraps the current networks as a :class:`GATSWorldModelEnv`; the
    networks plan in eval mode and are put in train mode only inside :meth:`update`.
    """

    def __init__(self, cfg: dict, num_actions: int, *, device: torch.device | str = "cpu"):
        self.cfg = copy.deepcopy(cfg)
        self.num_actions = num_actions
        self.device = torch.device(device)
        self.autocast = self.cfg.get("autocast")
        autocast_context(self.autocast, self.device)  # validates the name
        self.generator, self.critic, self.rp = (m.to(device) for m in build_world_model(self.cfg, num_actions))
        lcfg, o = self.cfg["loss"], self.cfg["optim"]
        self.gdm_loss = GDMLoss(self.generator, self.critic, rollout_steps=int(lcfg["rollout_steps"]),
                                lambda_l1=float(lcfg["lambda_l1"]), lambda_l2=float(lcfg["lambda_l2"]),
                                lambda_adv=float(lcfg.get("lambda_adv", 1.0)),
                                detach_rollout=bool(lcfg.get("detach_rollout", False)))
        self.rp_loss = RewardPredictorLoss(self.rp, class_weights=lcfg.get("rp_class_weights")).to(device)
        self.opt_g, self.opt_c = make_gdm_optimizers(
            self.generator, self.critic,
            generator_lr=float(o["generator"]["lr"]), generator_betas=tuple(o["generator"]["betas"]),
            generator_weight_decay=float(o["generator"]["weight_decay"]),
            critic_lr=float(o["critic"]["lr"]), critic_momentum=float(o["critic"]["momentum"]),
            critic_weight_decay=float(o["critic"]["weight_decay"]))
        self.opt_rp = make_reward_predictor_optimizer(
            self.rp, lr=float(o["reward_predictor"]["lr"]), betas=tuple(o["reward_predictor"]["betas"]),
            weight_decay=float(o["reward_predictor"]["weight_decay"]))
        self.history = int(self.cfg["model"]["action_seq_len"]) - 1
        self.seq_len = self.gdm_loss.rollout_steps + self.history
        self.updates = 0
        self._eval()

    def _eval(self):
        for net in (self.generator, self.critic, self.rp):
            net.eval()

    def make_env(self, action_spec, device="cpu") -> GATSWorldModelEnv:
        gen = make_gdm_generator_module(self.num_actions, generator=self.generator)
        rp = make_reward_predictor_module(self.num_actions, predictor=self.rp,
                                          in_keys=("pixels", "action", "next_frame"))
        return GATSWorldModelEnv(gen, rp, action_spec, device=device)

    def update(self, buffer) -> dict | None:
        """One GDM + RP step on ``batch_size`` sequences; returns its metrics, or None
        (nothing stepped) when the buffer has no valid window yet or the losses are not
        finite."""
        s = self.cfg["sampler"]
        rec = s.get("type", "recency") == "recency"
        try:
            seqs = sample_sequences(buffer, int(self.cfg["batch_size"]), self.seq_len,
                                    half_life=s.get("half_life") if rec else None,
                                    power=s.get("power") if rec else None,
                                    uniform_mix=float(s.get("uniform_mix", 0.0)) if rec else 0.0)
        except (RuntimeError, ValueError):
            return None  # not enough consecutive frames yet
        seqs = seqs.to(self.device)
        for net in (self.generator, self.critic, self.rp):
            net.train()
        try:
            with autocast_context(self.autocast, self.device):
                out = self.gdm_loss(gdm_batch_from_sequences(seqs, history=self.history))
                rp_out = self.rp_loss(seqs[:, self.history:].reshape(-1))
            total = out["loss_generator"] + out["loss_critic"] + rp_out["loss_reward"]
            if not torch.isfinite(total):
                return None
            for opt in (self.opt_g, self.opt_c, self.opt_rp):
                opt.zero_grad(set_to_none=True)
            total.backward()
            for opt in (self.opt_g, self.opt_c, self.opt_rp):
                opt.step()
        finally:
            self._eval()
        self.updates += 1
        return {"gdm/l2": float(out["l2"]), "gdm/wasserstein": float(out["wasserstein"]),
                "gdm/loss_reward": float(rp_out["loss_reward"].detach()), "gdm/rp_accuracy": float(rp_out["accuracy"])}

    def state_dict(self) -> dict:
        return {name: getattr(self, name).state_dict()
                for name in ("generator", "critic", "rp", "opt_g", "opt_c", "opt_rp")} | {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        for name in ("generator", "critic", "rp", "opt_g", "opt_c", "opt_rp"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
        self._eval()
