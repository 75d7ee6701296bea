"""DQN / Double DQN on TorchRL parts, for Atari and the Goldfish gridworld.

The loop is the one of TorchRL's ``sota-implementations/dqn``: a ``Collector``
(on ``collector.backend``: in this process, on TorchRL's multi-process workers, or on
Ray actors; see ``docs/scaling.md``) runs an epsilon-greedy
``QValueActor``; batches go to a ``TensorDictReplayBuffer``; ``DQNLoss`` (with
``double_dqn``) and a ``HardUpdate``/``SoftUpdate`` target network learn from
uniform samples. What is added here: checkpoints that resume a killed run,
periodic greedy evaluation, logs through ``torchrl.record.loggers`` and a tqdm bar.

Counting: "frames" are env steps summed over envs, as in TorchRL's collectors
(one Atari step is ``frame_skip`` = 4 emulator frames).
"""

from __future__ import annotations

import copy
import json
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from gats_rl.checkpoint import (
    CheckpointError,
    atomic_write_text,
    check_config_compatible,
    clean_run_dir,
    load_checkpoint,
    portable_paths,
    recover_dir,
    rng_state,
    save_run_state,
    set_rng_state,
    state_folder,
    truncate_scalar_logs,
)
from gats_rl.config import migrate_config
from gats_rl.data.persist import load_buffer, save_buffer
from gats_rl.envs.factory import make_env
from gats_rl.schema import validate_config
from gats_rl.trainers.builders import (
    WeightChecksum,
    buffer_capacity,
    collector_backend,
    evaluate_policy,
    label_workers,
    make_buffer,
    make_collector,
    make_egreedy,
    updates_earned,
)
from gats_rl.value.dqn import DQNLearner, load_dqn_policy, make_optimizer, make_q_network

__all__ = ["DQNTrainer", "train_dqn", "TrainingInterrupted", "RESUMABLE_CHANGES",
           # re-exported builders (their home is gats_rl.value / gats_rl.envs.factory)
           "make_env", "make_q_network", "make_optimizer", "load_dqn_policy"]

#: Settings that may change between a checkpoint and its resumed run.
RESUMABLE_CHANGES = ("collector.total_frames", "logger", "checkpoint", "eval", "run_dir", "device",
                     # Where and how many workers collect is not what is learned: a run may
                     # resume on another backend or worker count.
                     "collector.backend", "collector.num_workers", "collector.sync_every",
                     "collector.worker_threads", "collector.pin_workers", "collector.log_checksum",
                     "collector.ray",
                     # Nor which cores the emulator threads run on.
                     "env.atari.pin_threads")


class TrainingInterrupted(RuntimeError):
    """Raised by a ``stop_hook`` to simulate a crash (used by the resume tests)."""


# --------------------------------------------------------------------------- trainer
class DQNTrainer:
    """Runs DQN / Double DQN as configured by a preset (``gats-rl presets``: ``dqn_goldfish``, ``dqn_pong``, ...).

    Writes, under ``run_dir``: ``config.yaml``, the logger's files (CSV scalars by
    default: ``train/episode_return``, ``train/episode_return_raw``, ``train/loss``,
    ``train/eps``, ``train/fps``, ``eval/return``), ``checkpoint.pt`` (+ ``state/<version>/buffer``
    when ``checkpoint.save_buffer``: one atomic state, see ``docs/reliability.md``),
    ``episode_returns.csv`` and ``returns.png``.
    """

    #: Settings added after older checkpoints were written, and what their absence means
    #: (see ``check_config_compatible``).
    added_settings: dict = {}

    def __init__(self, cfg: dict, run_dir: str | Path, *, resume: bool = False,
                 stop_hook: Callable[[dict], None] | None = None):
        self.cfg = validate_config(copy.deepcopy(cfg))
        self.run_dir = Path(run_dir)
        self.stop_hook = stop_hook
        ckpt_path = self.run_dir / "checkpoint.pt"
        if not resume and ckpt_path.exists():
            raise FileExistsError(f"{self.run_dir} already holds a checkpoint; resume it or choose another run dir")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        seed = int(cfg.get("seed", 0))
        torch.manual_seed(seed)
        np.random.seed(seed)
        self.device = torch.device(cfg.get("device") or "cpu")

        self.env = make_env(cfg, seed=seed)
        self.q = make_q_network(cfg, self.env).to(self.device)
        self.greedy = make_egreedy(cfg, self.env.action_spec)
        # What picks the greedy action: Q itself here, a tree-search planner in GATS.
        self.actor = self._make_actor()
        stages = [self.actor, self.greedy]
        self.checksum = None
        #: (batch count, checksum of the weights sent) at every weight sync, with log_checksum.
        self.sync_log: list[tuple[int, float]] = []
        if cfg["collector"].get("log_checksum", False):
            self.checksum = WeightChecksum(self.actor)
            stages.append(self.checksum)
        self.policy = TensorDictSequential(*stages)
        self.backend, self.num_workers = collector_backend(self.cfg)
        self.learner = DQNLearner(self.q, self.env.action_spec, cfg)
        self.buffer = make_buffer(cfg, scratch_dir=self.run_dir / "buffer_storage")
        self.counters = {"frames": 0, "updates": 0, "episodes": 0, "update_credit": 0.0, "evals": 0,
                         "last_eval_frames": 0, "last_ckpt_frames": 0, "wall_time": 0.0, "batches": 0,
                         "weight_syncs": 0, "traj_id_offset": 0}
        self.episode_log: list[tuple[int, int, float, float]] = []  # (episode, frames, return, raw return)
        self.eval_log: list[tuple[int, float]] = []
        self._logger = None
        self._resumed = False
        if resume and ckpt_path.exists():
            self._load(ckpt_path)
        elif resume:
            # Killed before its first checkpoint: the run starts again from frame 0, so
            # what it logged before goes (and what a killed save left behind).
            clean_run_dir(self.run_dir, keep={})
            truncate_scalar_logs(self.run_dir / "logs", -1)
        import yaml

        atomic_write_text(self.run_dir / "config.yaml", yaml.safe_dump(self.cfg, sort_keys=False))

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "config": self.cfg,
            **self.learner.state_dict(),  # "loss", "optim", "target_updater"
            "greedy": self.greedy.state_dict(),
            "counters": dict(self.counters),
            "episode_log": [list(e) for e in self.episode_log],
            "eval_log": [list(e) for e in self.eval_log],
            "rng": rng_state(),
        }

    def _state_folders(self) -> dict:
        """Folders saved with each checkpoint, as one atomic state (name -> writer)."""
        if self.cfg["checkpoint"].get("save_buffer", False):
            return {"buffer": lambda d: save_buffer(self.buffer, d)}
        return {}

    def save(self) -> None:
        save_run_state(self.run_dir, self.state_dict(), self._state_folders())

    def _state_folder(self, state: dict, name: str) -> Path | None:
        """Where the checkpoint's folder ``name`` is (older runs kept it at ``RUN/name``)."""
        if state.get("folders") is not None:
            return state_folder(self.run_dir, state, name)
        legacy = recover_dir(self.run_dir / name)
        return legacy if legacy.exists() else None

    def _load(self, path: Path) -> None:
        state = load_checkpoint(path)
        clean_run_dir(self.run_dir, keep=state.get("folders"))  # what a killed save left behind
        state["config"] = migrate_config(state["config"])
        check_config_compatible(state["config"], self.cfg, mutable=RESUMABLE_CHANGES, added=self.added_settings)
        self.learner.load_state_dict(state)
        self.greedy.load_state_dict(state["greedy"])
        self.counters.update(state["counters"])
        self.episode_log = [tuple(e) for e in state["episode_log"]]
        self.eval_log = [tuple(e) for e in state["eval_log"]]
        set_rng_state(state["rng"])
        buf_dir = self._state_folder(state, "buffer")
        if self.cfg["checkpoint"].get("save_buffer", False) and buf_dir is not None:
            load_buffer(self.buffer, buf_dir, "the run's saved replay buffer")
            expected = min(self.counters["frames"], buffer_capacity(self.cfg))
            if len(self.buffer) != expected:
                raise CheckpointError(
                    f"{buf_dir} holds {len(self.buffer)} transitions, but the checkpoint's {self.counters['frames']} "
                    f"frames mean {expected}: the buffer and the checkpoint are not one state (a kill during a save "
                    f"of an older gats_rl?). Delete {buf_dir} to resume with an empty buffer.")
        elif self.counters["frames"] > 0:
            why = ("the checkpoint holds no buffer (checkpoint.save_buffer was false when it was written)"
                   if self.cfg["checkpoint"].get("save_buffer", False) else "checkpoint.save_buffer is false")
            warnings.warn(
                f"resuming {self.run_dir} at frame {self.counters['frames']} with an EMPTY replay buffer: {why}, "
                f"so the transitions collected before the kill are lost and learning restarts from new data after "
                f"learning_starts. Set checkpoint.save_buffer=true to keep them (cost: docs/reliability.md).",
                stacklevel=2)
        self._load_state(state)
        # Rows logged after the checkpoint are logged again from here: drop them.
        truncate_scalar_logs(self.run_dir / "logs", self.counters["frames"])
        # The envs restart from a reset: their emulator state is not checkpointed.
        self.env.set_seed(int(self.cfg.get("seed", 0)) + 7919 * (self.counters["frames"] + 1))
        self._resumed = True

    def _load_state(self, state: dict) -> None:
        """What a subclass restores from the loaded checkpoint (read once)."""

    # ---------------------------------------------------------------- pieces
    @property
    def logger(self):
        if self._logger is None:
            lcfg = self.cfg["logger"]
            backend = lcfg.get("backend", "csv")
            self._logger = get_logger(backend, logger_name=str(self.run_dir), experiment_name="logs") if backend else None
        return self._logger

    def _log(self, name: str, value: float, step: int) -> None:
        if self.logger is not None:
            self.logger.log_scalar(name, float(value), step=step)

    def _make_collector(self):
        # Each batch is copied into the replay buffer before the next one is collected.
        return make_collector(self.cfg, self.env, self.policy, frames_done=self.counters["frames"], reuse_batch=True)

    #: Policy outputs not stored in the replay buffer (the loss recomputes them).
    policy_output_keys = ("action_value", "chosen_action_value")

    def _make_actor(self):
        return self.q

    def _sample_batch(self):
        return self.buffer.sample().to(self.device)

    def _before_collect(self) -> None:
        """Called once before the collector is built (GATS sets its planning switch here)."""

    def _after_batch(self, data) -> None:
        """Called after each collected batch is stored (GATS stores its generated transitions here)."""

    def _update(self, num_updates: int) -> float | None:
        losses = []
        for _ in range(num_updates):
            batch = self._sample_batch()
            losses.append(self.learner.update(batch))
            self.counters["updates"] += 1
            self._after_update(batch)
        return float(torch.stack(losses).mean()) if losses else None

    def _after_update(self, batch) -> None:
        """Called after each Q update with its batch (GATS trains its optimism bonus here)."""

    def evaluate(self) -> float:
        """Mean return of ``eval.episodes`` greedy episodes (epsilon ``eval.eps``) of the eval actor."""
        seed = int(self.cfg.get("seed", 0)) + 10_000 + self.counters["evals"]
        ret = evaluate_policy(self.cfg, getattr(self, "eval_actor", self.actor), seed)
        self.counters["evals"] += 1
        return ret

    # ---------------------------------------------------------------- loop
    def train(self) -> dict:
        cfg = self.cfg
        ccfg, ucfg = cfg["collector"], cfg["updates"]
        total = int(ccfg["total_frames"])
        learning_starts = int(ucfg.get("learning_starts", ccfg.get("init_random_frames", 0)))
        update_every = float(ucfg["update_every"])
        eval_every = int(cfg["eval"].get("every_frames", 0) or 0)
        ckpt_every = int(cfg["checkpoint"].get("every_frames", 0) or 0)
        if self.counters["frames"] >= total:
            return self.summary()
        self._before_collect()
        sync_every = int(ccfg.get("sync_every", 1) or 1)
        # Trajectory ids of this collector start after every id stored before (a resume).
        self._traj_offset_at_start = int(self.counters.get("traj_id_offset", 0))
        collector = self._make_collector()
        # Redraw less often when the bar goes to a file (CI logs, nohup).
        bar = tqdm(total=total, initial=self.counters["frames"], unit="frame", dynamic_ncols=True,
                   mininterval=0.1 if sys.stderr.isatty() else 30.0,
                   disable=not cfg["logger"].get("progress", True), desc=cfg["logger"].get("exp_name", "dqn"))
        t_start = time.time()
        wall0 = self.counters["wall_time"]
        try:
            t_batch = time.time()
            for data in collector:
                if self.backend != "direct":
                    data = label_workers(data, self.num_workers, self._traj_offset_at_start)
                    self.counters["traj_id_offset"] = max(self.counters["traj_id_offset"],
                                                          int(data["collector", "traj_ids"].max()) + 1)
                data = data.reshape(-1)
                n = data.numel()
                self.counters["batches"] += 1
                # The policy's outputs are recomputed by the loss: no need to store them.
                self.buffer.extend(data.exclude(*self.policy_output_keys))
                self.counters["frames"] += n
                self._after_batch(data)
                self.greedy.step(n)
                frames = self.counters["frames"]
                self._log_episodes(data, frames)
                loss = None
                # Only frames past learning_starts earn updates (a batch may straddle it).
                if frames > learning_starts:
                    k, self.counters["update_credit"] = updates_earned(self.counters["update_credit"], frames, n,
                                                                       update_every, learning_starts)
                    loss = self._update(k)
                if self.backend != "direct" and self.counters["batches"] % sync_every == 0:
                    # The learner's weights to the workers (process backend: in place, into
                    # the memory the workers' policies read; Ray: sent to each actor).
                    collector.update_policy_weights_()
                    self.counters["weight_syncs"] += 1
                    if self.checksum is not None:  # what the workers act with from the next batch on
                        self.sync_log.append((self.counters["batches"], self.checksum.checksum()))
                self.counters["wall_time"] = wall0 + (time.time() - t_start)
                if loss is not None:
                    self._log("train/loss", loss, frames)
                self._log("train/eps", float(self.greedy.eps), frames)
                now = time.time()
                self._log("train/fps", n / max(now - t_batch, 1e-9), frames)  # collection + updates
                t_batch = now
                if eval_every and frames - self.counters["last_eval_frames"] >= eval_every:
                    self.counters["last_eval_frames"] = frames
                    ret = self.evaluate()
                    self.eval_log.append((frames, ret))
                    self._log("eval/return", ret, frames)
                    bar.set_postfix(eval_return=f"{ret:.3f}", refresh=False)
                if ckpt_every and frames - self.counters["last_ckpt_frames"] >= ckpt_every:
                    self.counters["last_ckpt_frames"] = frames
                    self.save()
                bar.update(n)
                if self.stop_hook is not None:
                    self.stop_hook(self.counters)
        finally:
            bar.close()
            collector.shutdown()
        self.save()
        self.write_outputs()
        return self.summary()

    def _log_episodes(self, data, frames):
        done = data["next", "done"].reshape(-1)
        if not done.any():
            return
        rets = data["next", "episode_reward"].reshape(-1)[done]
        raw_key = ("next", "episode_reward_raw")
        raws = data[raw_key].reshape(-1)[done] if raw_key in data.keys(True) else rets
        for r, rr in zip(rets.tolist(), raws.tolist()):
            self.counters["episodes"] += 1
            self.episode_log.append((self.counters["episodes"], frames, r, rr))
        self._log("train/episode_return", float(rets.mean()), frames)
        self._log("train/episode_return_raw", float(raws.mean()), frames)

    def summary(self) -> dict:
        rets = [e[2] for e in self.episode_log]
        tail = rets[-max(1, len(rets) // 10):] if rets else []
        return {
            **{k: v for k, v in self.counters.items() if k != "update_credit"},
            "buffer_size": len(self.buffer),
            "mean_return_last_10pct": float(np.mean(tail)) if tail else float("nan"),
            "last_eval_return": self.eval_log[-1][1] if self.eval_log else float("nan"),
            "run_dir": str(self.run_dir),
        }

    def write_outputs(self) -> None:
        """``episode_returns.csv``, ``eval_returns.csv``, ``summary.json`` and ``returns.png``."""
        with open(self.run_dir / "episode_returns.csv", "w") as f:
            f.write("episode,frames,return,return_raw\n")
            for e in self.episode_log:
                f.write(f"{e[0]},{e[1]},{e[2]:.6g},{e[3]:.6g}\n")
        with open(self.run_dir / "eval_returns.csv", "w") as f:
            f.write("frames,return\n")
            for fr, r in self.eval_log:
                f.write(f"{fr},{r:.6g}\n")
        with open(self.run_dir / "summary.json", "w") as f:  # paths relative to the run folder
            json.dump(portable_paths(self.summary(), self.run_dir, ("run_dir",)), f, indent=2)
        plot_returns(self.episode_log, self.eval_log, self.run_dir / "returns.png",
                     title=f"{self.cfg['logger'].get('exp_name', 'dqn')}: {self.cfg['env']['name']}")


def plot_returns(episode_log, eval_log, path, title="") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    if episode_log:
        frames = np.array([e[1] for e in episode_log])
        rets = np.array([e[2] for e in episode_log])
        ax.plot(frames, rets, ".", alpha=0.15, ms=2, label="training episodes")
        w = max(1, len(rets) // 50)
        if len(rets) >= w:
            smooth = np.convolve(rets, np.ones(w) / w, mode="valid")
            ax.plot(frames[w - 1:], smooth, lw=2, label=f"training (mean of {w})")
    if eval_log:
        ax.plot([e[0] for e in eval_log], [e[1] for e in eval_log], "o-", label="greedy evaluation")
    ax.set_xlabel("env steps (frames)")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if episode_log or eval_log:
        ax.legend(loc="lower right")
    else:
        ax.text(0.5, 0.5, "no episode finished yet", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def train_dqn(cfg: dict, run_dir: str | Path | None = None, *, resume: bool = False, **kwargs) -> dict:
    """Builds a :class:`DQNTrainer` and trains it; returns its summary."""
    if run_dir is None:
        lcfg = cfg["logger"]
        run_dir = Path(lcfg.get("log_dir", "runs")) / f"{lcfg.get('exp_name', 'dqn')}-{time.strftime('%Y%m%d-%H%M%S')}"
    trainer = DQNTrainer(cfg, run_dir, resume=resume, **kwargs)
    return trainer.train()
