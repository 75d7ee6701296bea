"""Algorithm 1 of the paper (GATS), written once, as named phases on TorchRL parts.
Open this file first: ``gats-rl gats``, ``gats-rl dqn`` and ``examples/gats/main.py``
run this loop.

One turn of the loop per collector batch::

    for data in collector:                 # 1. collect: the policy acts, a TensorDictSequential of
                                           #    planner -> Dyna-Q stage -> optimism -> epsilon-greedy
        data = loop.store(data)            # 2. store: the real transitions into the replay buffer,
                                           #    epsilon annealed, finished episodes logged
        loop.update_world_model(n)         # 3. world model: GDM + RP steps (planner.model: gdm),
                                           #    each followed by a Q' step (q_prime.enabled)
        loop.update_q(n)                   # 4. Q: Double DQN steps on real (+ Dyna-Q generated)
                                           #    batches, each followed by a C step on the same batch
                                           #    (optimism.enabled); the target network follows
        loop.sync_weights(collector)       # 5. collector workers get the learner's weights
        loop.evaluate_if_due()             # 6. eval: greedy episodes of the planner
        loop.checkpoint_if_due()           # 7. checkpoint: one atomic run state
    loop.finish()                          # last checkpoint, CSVs, summary.json, returns.png

:meth:`GATSTrainer.train` is this loop with a progress bar, wall-clock logs and the
``stop_hook`` of the resume tests; ``examples/gats/main.py`` spells the same phases out
with timings, and a test checks that both give the same run.

**DQN is the same loop with no planner and no world model**: a preset without a
``planner`` section (``dqn_goldfish``, ``dqn_pong``) acts with Q itself, and phases 3
and the C steps do nothing.

What each phase reads and writes, by tensordict key:

* 1 (the policy): reads the env's observation keys (``observation`` or ``pixels``);
  the planner writes ``plan_value`` / ``chosen_plan_value`` (``Xi``) and, with Dyna-Q,
  ``search_tree``, which the Dyna-Q stage consumes; the optimism stage writes
  ``optimistic_value``; all write ``action``.
* 2: stores the batch without :data:`~gats_rl.trainers.builders.POLICY_OUTPUT_KEYS`
  (the losses recompute them); reads ``("next", "done")`` and
  ``("next", "episode_reward")`` for the episode log.
* 3: the world model reads windows of ``pixels``, ``action``, ``("next", "reward")``
  from the replay buffer; Q' reads ``pixels`` and ``action``.
* 4: ``DQNLoss`` reads the Q network's in-keys, ``action``, ``("next", ...)``,
  ``("next", "reward")``, ``("next", "done")``, ``("next", "terminated")``; C reads the
  same batch with its reward swapped for the Wasserstein bonus.

Counting: "frames" are env steps summed over envs, as in TorchRL's collectors (one Atari
step is ``frame_skip`` = 4 emulator frames).
"""

from __future__ import annotations

import contextlib
import copy
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from tqdm.auto import tqdm

from gats_rl.checkpoint import CheckpointError, rng_state
from gats_rl.data.persist import load_buffer, save_buffer
from gats_rl.envs.factory import make_env
from gats_rl.planners import PlanningSwitch
from gats_rl.schema import validate_config
from gats_rl.trainers.builders import (
    POLICY_OUTPUT_KEYS,
    buffer_capacity,
    evaluate_policy,
    make_buffer,
    make_dyna,
    make_egreedy,
    make_model_env,
    make_optimism,
    make_planner,
    make_q_prime,
    make_world_model,
    pixel_key,
    sample_batch,
    update_bonus_network,
    updates_earned,
)
from gats_rl.trainers.collectors import (
    WeightChecksum,
    collector_backend,
    label_workers,
    make_collector,
)
from gats_rl.trainers.run import RunFolder, RunInterrupted, stop_on_sigint
from gats_rl.value.dqn import DQNLearner, make_q_network

__all__ = ["GATSParts", "build_parts", "GATSTrainer", "DQNTrainer", "train", "TrainingInterrupted",
           "RESUMABLE_CHANGES", "plot_returns", "default_run_dir", "log_phase_timings"]

#: Settings that may change between a checkpoint and its resumed run.
RESUMABLE_CHANGES = ("collector.total_frames", "logger", "checkpoint", "eval", "run_dir", "device",
                     # Where and how many workers collect is not what is learned: a run may
                     # resume on another backend or worker count.
                     "collector.backend", "collector.num_workers", "collector.sync_every",
                     "collector.worker_threads", "collector.pin_workers", "collector.log_checksum",
                     "collector.ray",
                     # Nor how many emulator threads there are, or which cores they run on.
                     "env.atari.num_threads", "env.atari.pin_threads")


class TrainingInterrupted(RuntimeError):
    """Raised by a ``stop_hook`` to simulate a crash (used by the resume tests)."""


# --------------------------------------------------------------------------- the parts
@dataclass
class GATSParts:
    """What Algorithm 1 is built from (:func:`build_parts`); a part whose switch is off is None.

    ``actor`` picks the greedy action (Q itself for DQN; the planner's stages for GATS,
    behind the warm-up ``switch`` when ``planner.start_frames > 0``); ``policy`` is the
    collector's (``actor`` -> ``greedy`` [-> ``checksum``]); ``eval_actor`` is the greedy
    planner of evaluation (no optimism bonus; the Dyna-Q stage only drops the tree)."""

    env: object
    q: object
    greedy: object
    actor: object
    eval_actor: object
    policy: object
    learner: DQNLearner
    buffer: object
    world_model: object = None
    model_env: object = None
    q_prime: object = None
    planner: object = None
    dyna: object = None
    generated: object = None
    bonus: object = None
    c_learner: object = None
    c_net: object = None
    switch: object = None
    checksum: object = None


def build_parts(cfg: dict, *, seed: int, scratch_dir: Path | None = None) -> GATSParts:
    """Every part of the loop from a validated config, in a fixed order (the networks'
    initial weights come from the global RNG, seeded just before)."""
    device = torch.device(cfg["device"] or "cpu")
    env = make_env(cfg, seed=seed)
    q = make_q_network(cfg, env).to(device)
    greedy = make_egreedy(cfg, env.action_spec)
    parts = dict(env=env, q=q, greedy=greedy)
    actor = eval_actor = q
    if "planner" in cfg:
        parts["world_model"] = world_model = make_world_model(cfg, env)
        parts["model_env"] = model_env = make_model_env(cfg, env, world_model)
        # Q' (paper appendix "Q function on generated frames"): a second Q network, fit
        # to the DQN's values on generated frames, bootstraps the leaves (which are generated).
        parts["q_prime"] = q_prime = make_q_prime(cfg, env, q, world_model)
        parts["planner"] = planner = make_planner(cfg, model_env, q_prime.network if q_prime else q)
        dyna, generated = make_dyna(cfg, planner)
        bonus, c_learner, optimistic = make_optimism(cfg, env, planner, world_model)
        parts.update(dyna=dyna, generated=generated, bonus=bonus, c_learner=c_learner)
        if bonus is not None:
            parts["c_net"] = optimistic.bonus_module  # the network C the learner trains
            # The paper explores by optimism, not epsilon-greedy.
            for name in ("eps", "eps_init", "eps_end"):
                getattr(greedy, name).zero_()
        stages = [s for s in (planner, dyna, optimistic) if s is not None]
        actor = TensorDictSequential(*stages) if len(stages) > 1 else planner
        eval_actor = TensorDictSequential(planner, dyna) if dyna is not None else planner
        backend, _ = collector_backend(cfg)
        if dyna is not None and backend != "direct":
            raise ValueError(
                f"dyna.enabled with collector.backend {backend!r} is not supported yet: the workers' planners "
                "would pick the generated transitions in their own processes, away from the learner's Dyna "
                "buffer. Use collector.backend=direct for GATS + Dyna-Q.")
        if cfg["planner"]["start_frames"] > 0:
            # A buffer, not a callable on the loop: it reaches remote workers with the weights.
            actor = parts["switch"] = PlanningSwitch(q, actor)
    stages = [actor, greedy]
    if cfg["collector"]["log_checksum"]:
        parts["checksum"] = WeightChecksum(actor)
        stages.append(parts["checksum"])
    learner = DQNLearner(q, env.action_spec, cfg)
    buffer = make_buffer(cfg, scratch_dir=scratch_dir)
    return GATSParts(actor=actor, eval_actor=eval_actor, policy=TensorDictSequential(*stages), learner=learner,
                     buffer=buffer, **parts)


# --------------------------------------------------------------------------- the loop
class GATSTrainer:
    """Algorithm 1 on a run folder: the parts of :func:`build_parts`, the phases of the
    module docstring as methods, and :meth:`train`, the loop that runs them.

    Its parts are attributes (``trainer.planner``, ``trainer.world_model``, ...: the
    fields of :class:`GATSParts`). Presets: ``gats_goldfish``, ``gats_pong``; with no
    ``planner`` section (``dqn_goldfish``, ``dqn_pong``) it is DQN / Double DQN.

    Writes, under ``run_dir``: ``config.yaml``, the logger's files (CSV scalars by
    default: ``train/episode_return``, ``train/episode_return_raw``, ``train/loss``,
    ``train/eps``, ``train/fps``, ``eval/return``, and with the world model ``gdm/*``
    and ``q_prime/q_gap``), ``checkpoint.pt`` (+ ``state/<version>/buffer`` and
    ``generated_buffer`` when ``checkpoint.save_buffer``: one atomic state, see
    ``docs/reliability.md``), ``episode_returns.csv``, ``eval_returns.csv``,
    ``summary.json`` and ``returns.png``.

    Args:
        cfg: the config (validated here).
        run_dir: the run folder.
        resume: continue from its checkpoint.
        stop_hook: called with the counters after every batch (the resume tests raise
            :class:`TrainingInterrupted` there).
        on_batch: called with ``(trainer, batch)`` after each batch is stored.
        reuse_batch: the direct collector yields its own batch buffer, overwritten by the
            next batch (each batch is copied into the replay buffer before the next).
    """

    def __init__(self, cfg: dict, run_dir: str | Path, *, resume: bool = False,
                 stop_hook: Callable[[dict], None] | None = None,
                 on_batch: Callable[[GATSTrainer, TensorDictBase], None] | None = None, reuse_batch: bool = True):
        self.cfg = cfg = validate_config(copy.deepcopy(cfg))
        self.run = RunFolder(run_dir, cfg, resume=resume, mutable=RESUMABLE_CHANGES)
        self.run_dir = self.run.path
        self.stop_hook, self.on_batch, self.reuse_batch = stop_hook, on_batch, reuse_batch
        self.seed = self.run.seed()
        self.device = torch.device(cfg["device"] or "cpu")
        self.parts = build_parts(cfg, seed=self.seed, scratch_dir=self.run_dir / "buffer_storage")
        self.backend, self.num_workers = collector_backend(cfg)
        ccfg, ucfg = cfg["collector"], cfg["updates"]
        self.total = int(ccfg["total_frames"])
        self.learning_starts = int(ucfg.get("learning_starts", ccfg["init_random_frames"]))
        self.eval_every = int(cfg["eval"]["every_frames"] or 0)
        self.ckpt_every = int(cfg["checkpoint"].get("every_frames", 0) or 0)
        self.save_buffers = bool(cfg["checkpoint"].get("save_buffer", False))
        self._room_checked = False  # (the buffers' room, at the first batch: check_buffer_room)
        self.counters = {"frames": 0, "updates": 0, "episodes": 0, "update_credit": 0.0, "evals": 0,
                         "last_eval_frames": 0, "last_ckpt_frames": 0, "wall_time": 0.0, "batches": 0,
                         "weight_syncs": 0, "traj_id_offset": 0}
        #: (batch count, checksum of the weights sent) at every weight sync, with log_checksum.
        self.sync_log: list[tuple[int, float]] = []
        self.episode_log: list[tuple[int, int, float, float]] = []  # (episode, frames, return, raw return)
        self.eval_log: list[tuple[int, float]] = []
        self._traj_offset_at_start = 0
        if self.run.state is not None:
            self._load(self.run.state)
        self.run.write_config()

    def __getattr__(self, name):
        # The parts (trainer.q, trainer.planner, ...): fields of self.parts.
        parts = self.__dict__.get("parts")
        if parts is not None and name in GATSParts.__dataclass_fields__:
            return getattr(parts, name)
        raise AttributeError(f"{type(self).__name__!r} has no attribute {name!r}")

    # ---------------------------------------------------------------- 1. collect
    def make_collector(self):
        """The TorchRL ``Collector`` of the policy for the frames left (``collector.backend``)."""
        self._traj_offset_at_start = int(self.counters["traj_id_offset"])  # ids after every id stored before
        self.update_switch()
        return make_collector(self.cfg, self.env, self.policy, frames_done=self.counters["frames"],
                              reuse_batch=self.reuse_batch)

    def update_switch(self) -> None:
        """The planner acts from ``planner.start_frames`` on (Q before: the authors' warm-up)."""
        if self.switch is not None:
            self.switch.set_active(self.counters["frames"] >= self.cfg["planner"]["start_frames"])

    # ---------------------------------------------------------------- 2. store
    def store(self, data: TensorDictBase) -> TensorDictBase:
        """The batch, flattened, into the replay buffer (without the policy's outputs, which
        the losses recompute); counters, epsilon, the planning switch and the episode log
        follow. Returns the flat batch."""
        if self.backend != "direct":
            data = label_workers(data, self.num_workers, self._traj_offset_at_start)
            self.counters["traj_id_offset"] = max(self.counters["traj_id_offset"],
                                                  int(data["collector", "traj_ids"].max()) + 1)
        data = data.reshape(-1)
        n = data.numel()
        self.counters["batches"] += 1
        batch = data.exclude(*POLICY_OUTPUT_KEYS)
        if not self._room_checked:  # (TorchRL's storages allocate their whole capacity at the first write)
            self._room_checked = True
            check_buffer_room(self.buffer, batch, "buffer.size", self.cfg["buffer"]["size"], pixel_key(self.cfg))
            if self.generated is not None:
                check_buffer_room(self.generated, batch, "dyna.buffer_size", self.cfg["dyna"]["buffer_size"],
                                  pixel_key(self.cfg))
        self.buffer.extend(batch)
        self.counters["frames"] += n
        self.update_switch()
        self.greedy.step(n)
        self._log_episodes(data)
        self.run.log("train/eps", float(self.greedy.eps), self.counters["frames"])
        return data

    def _log_episodes(self, data: TensorDictBase) -> None:
        done = data["next", "done"].reshape(-1)
        if not done.any():
            return
        frames = self.counters["frames"]
        rets = data["next", "episode_reward"].reshape(-1)[done]
        raw_key = ("next", "episode_reward_raw")
        raws = data[raw_key].reshape(-1)[done] if raw_key in data.keys(True) else rets
        for r, rr in zip(rets.tolist(), raws.tolist()):
            self.counters["episodes"] += 1
            self.episode_log.append((self.counters["episodes"], frames, r, rr))
        self.run.log("train/episode_return", float(rets.mean()), frames)
        self.run.log("train/episode_return_raw", float(raws.mean()), frames)

    # ---------------------------------------------------------------- 3. world model (+ Q')
    def update_world_model(self, n: int) -> int:
        """GDM + RP steps, one per ``world_model.update_every`` frames past
        ``world_model.learning_starts`` (paper: every 16 decision steps, 4x less often than
        Q), each followed by a Q' step, which fits Q' to Q on the model just updated.
        Returns the steps taken."""
        if self.world_model is None:
            return 0
        wcfg, frames = self.cfg["world_model"], self.counters["frames"]
        k, self.counters["gdm_credit"] = updates_earned(self.counters.get("gdm_credit", 0.0), frames, n,
                                                        float(wcfg["update_every"]), int(wcfg["learning_starts"]))
        for _ in range(k):
            metrics = self.world_model.update(self.buffer)
            if metrics is not None:
                for name, value in metrics.items():
                    self.run.log(name, value, frames)
                if self.q_prime is not None:
                    self.run.log("q_prime/q_gap", self.q_prime.update(self.buffer.sample().to(self.device)), frames)
        self.counters["gdm_updates"] = self.world_model.updates
        return k

    # ---------------------------------------------------------------- 4. Q (+ C)
    def sample_batch(self) -> TensorDictBase:
        """A Q batch: real transitions, and a ``dyna.generated_fraction`` of generated ones with Dyna-Q."""
        return sample_batch(self.cfg, self.buffer, self.dyna, self.generated).to(self.device)

    def update_q(self, n: int) -> float | None:
        """Q steps, one per ``updates.update_every`` frames past ``updates.learning_starts``
        (the target network follows inside each step), each followed by a step of the
        optimism bonus network C on the same batch. Returns the mean loss, or None."""
        frames = self.counters["frames"]
        if frames <= self.learning_starts:
            return None
        # Only frames past learning_starts earn updates (a batch may straddle it).
        k, self.counters["update_credit"] = updates_earned(self.counters["update_credit"], frames, n,
                                                           float(self.cfg["updates"]["update_every"]),
                                                           self.learning_starts)
        losses, c_losses = [], []
        for _ in range(k):
            batch = self.sample_batch()
            losses.append(self.learner.update(batch))
            self.counters["updates"] += 1
            if self.bonus is not None:
                c_losses.append(update_bonus_network(self.bonus, self.c_learner, batch))
        if c_losses:
            self.run.log("optimism/loss", float(torch.stack(c_losses).mean()), frames)
        if not losses:
            return None
        loss = float(torch.stack(losses).mean())
        self.run.log("train/loss", loss, frames)
        return loss

    # ---------------------------------------------------------------- 5. weights to the workers
    def sync_weights(self, collector) -> None:
        """Every ``collector.sync_every`` batches, the learner's weights to the workers
        (process backend: in place, into the memory the workers' policies read; Ray: sent
        to each actor). Nothing to do in one process."""
        if self.backend == "direct" or self.counters["batches"] % int(self.cfg["collector"]["sync_every"] or 1):
            return
        collector.update_policy_weights_()
        self.counters["weight_syncs"] += 1
        if self.checksum is not None:  # what the workers act with from the next batch on
            self.sync_log.append((self.counters["batches"], self.checksum.checksum()))

    # ---------------------------------------------------------------- 6. eval
    def evaluate(self) -> float:
        """Mean return of ``eval.episodes`` greedy episodes (epsilon ``eval.eps``) of the eval actor."""
        seed = self.seed + 10_000 + self.counters["evals"]
        if self.dyna is not None:
            self.dyna.recording = False
        try:
            ret = evaluate_policy(self.cfg, self.eval_actor, seed)
        finally:
            if self.dyna is not None:
                self.dyna.recording = True
        self.counters["evals"] += 1
        return ret

    def evaluate_if_due(self) -> float | None:
        """:meth:`evaluate` every ``eval.every_frames`` frames (logged, kept for ``eval_returns.csv``)."""
        frames = self.counters["frames"]
        if not self.eval_every or frames - self.counters["last_eval_frames"] < self.eval_every:
            return None
        self.counters["last_eval_frames"] = frames
        ret = self.evaluate()
        self.eval_log.append((frames, ret))
        self.run.log("eval/return", ret, frames)
        return ret

    # ---------------------------------------------------------------- 7. checkpoint
    def checkpoint_if_due(self) -> None:
        frames = self.counters["frames"]
        if self.ckpt_every and frames - self.counters["last_ckpt_frames"] >= self.ckpt_every:
            self.counters["last_ckpt_frames"] = frames
            self.save()

    def state_dict(self) -> dict:
        state = {
            "config": self.cfg,
            **self.learner.state_dict(),  # "loss", "optim", "target_updater"
            "greedy": self.greedy.state_dict(),
            "counters": dict(self.counters),
            "episode_log": [list(e) for e in self.episode_log],
            "eval_log": [list(e) for e in self.eval_log],
            "rng": rng_state(),
        }
        if self.world_model is not None:
            state["world_model"] = self.world_model.state_dict()
        if self.q_prime is not None:
            state["q_prime"] = self.q_prime.state_dict()
        if self.bonus is not None:
            state["optimism"] = self.c_learner.state_dict()
        return state

    def save(self) -> None:
        """The checkpoint, with the replay buffers when ``checkpoint.save_buffer`` (one atomic state)."""
        folders = {}
        if self.save_buffers:
            folders["buffer"] = lambda d: save_buffer(self.buffer, d)
            if self.dyna is not None:
                folders["generated_buffer"] = lambda d: save_buffer(self.generated, d)
        self.run.save(self.state_dict(), folders)

    def _load(self, state: dict) -> None:
        self.learner.load_state_dict(state)
        self.greedy.load_state_dict(state["greedy"])
        self.counters.update(state["counters"])
        self.episode_log = [tuple(e) for e in state["episode_log"]]
        self.eval_log = [tuple(e) for e in state["eval_log"]]
        self._load_buffer()
        if self.world_model is not None:
            self.world_model.load_state_dict(state["world_model"])
            if self.q_prime is not None:
                self.q_prime.load_state_dict(state["q_prime"])
            if self.bonus is not None:
                self.c_learner.load_state_dict(state["optimism"])
        gen_dir = self.run.folder("generated_buffer")
        if self.dyna is not None and self.save_buffers and gen_dir is not None:
            load_buffer(self.generated, gen_dir, "the run's saved Dyna-Q buffer")
        self.run.resumed_at(self.counters["frames"])
        # The envs restart from a reset: their emulator state is not checkpointed.
        self.env.set_seed(self.seed + 7919 * (self.counters["frames"] + 1))

    def _load_buffer(self) -> None:
        buf_dir, frames = self.run.folder("buffer"), self.counters["frames"]
        if self.save_buffers and buf_dir is not None:
            load_buffer(self.buffer, buf_dir, "the run's saved replay buffer")
            expected = min(frames, buffer_capacity(self.cfg))
            if len(self.buffer) != expected:
                raise CheckpointError(
                    f"{buf_dir} holds {len(self.buffer)} transitions, but the checkpoint's {frames} "
                    f"frames mean {expected}: the buffer and the checkpoint are not one state (a kill during a save "
                    f"of an older gats_rl?). Delete {buf_dir} to resume with an empty buffer.")
        elif frames > 0:
            why = ("the checkpoint holds no buffer (checkpoint.save_buffer was false when it was written)"
                   if self.save_buffers else "checkpoint.save_buffer is false")
            warnings.warn(
                f"resuming {self.run_dir} at frame {frames} with an EMPTY replay buffer: {why}, "
                f"so the transitions collected before the kill are lost and learning restarts from new data after "
                f"learning_starts. Set checkpoint.save_buffer=true to keep them (cost: docs/reliability.md).",
                stacklevel=3)

    # ---------------------------------------------------------------- the loop
    def train(self) -> dict:
        """Runs the phases for every batch up to ``collector.total_frames``; returns :meth:`summary`."""
        if self.counters["frames"] >= self.total:
            # A finished run resumed (killed after its last save, or before its outputs):
            # its outputs again, from the checkpoint, so that every file it names exists.
            self.write_outputs()
            return self.summary()
        collector = self.make_collector()
        logger_cfg = self.cfg["logger"]
        # Redraw less often when the bar goes to a file (CI logs, nohup).
        bar = tqdm(total=self.total, initial=self.counters["frames"], unit="frame", dynamic_ncols=True,
                   mininterval=0.1 if sys.stderr.isatty() else 30.0, disable=not logger_cfg["progress"],
                   desc=logger_cfg.get("exp_name", "dqn"))
        t_start, wall0 = time.time(), self.counters["wall_time"]
        scope = contextlib.ExitStack()
        try:
            stop = scope.enter_context(stop_on_sigint())
            t_batch = time.time()
            for data in collector:                          # 1. collect
                data = self.store(data)                     # 2. store
                n = data.numel()
                if self.on_batch is not None:
                    self.on_batch(self, data)
                self.update_world_model(n)                  # 3. world model (+ Q')
                self.update_q(n)                            # 4. Q (+ C), target
                self.sync_weights(collector)                # 5. weights to the workers
                self.counters["wall_time"] = wall0 + (time.time() - t_start)
                now = time.time()
                self.run.log("train/fps", n / max(now - t_batch, 1e-9), self.counters["frames"])  # collect + learn
                t_batch = now
                ret = self.evaluate_if_due()                # 6. eval
                if ret is not None:
                    bar.set_postfix(eval_return=f"{ret:.3f}", refresh=False)
                self.checkpoint_if_due()                    # 7. checkpoint
                bar.update(n)
                if stop.asked:  # SIGINT: a checkpoint here, at a batch's end, then stop
                    self.save()
                    raise RunInterrupted(self.run.path, f"frame {self.counters['frames']:,}")
                if self.stop_hook is not None:
                    self.stop_hook(self.counters)
        finally:
            scope.close()
            bar.close()
            collector.shutdown()
        return self.finish()

    def finish(self) -> dict:
        """The last checkpoint and the run's outputs; returns :meth:`summary`."""
        self.save()
        self.write_outputs()
        return self.summary()

    def summary(self) -> dict:
        rets = [e[2] for e in self.episode_log]
        tail = rets[-max(1, len(rets) // 10):] if rets else []
        out = {
            **{k: v for k, v in self.counters.items() if k != "update_credit"},
            "buffer_size": len(self.buffer),
            "mean_return_last_10pct": float(np.mean(tail)) if tail else float("nan"),
            "last_eval_return": self.eval_log[-1][1] if self.eval_log else float("nan"),
            "run_dir": str(self.run_dir),
        }
        if self.planner is not None:
            out["planner_depth"] = self.planner.depth
        if self.dyna is not None:
            out["generated_buffer_size"] = len(self.generated)
        return out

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
        self.run.write_json("summary.json", self.summary(), ("run_dir",))
        plot_returns(self.episode_log, self.eval_log, self.run_dir / "returns.png",
                     title=f"{self.cfg['logger'].get('exp_name', 'dqn')}: {self.cfg['env']['name']}")


#: DQN / Double DQN is the same loop, on a preset without a ``planner`` section.
DQNTrainer = GATSTrainer


def check_buffer_room(buffer, batch: TensorDictBase, key: str, value, pixel_key: str | None) -> None:
    """Refuses a replay buffer whose capacity, at ``batch``'s bytes per transition, does not
    fit this machine: in memory for a tensor storage, on disk for a memmap one. Before its
    first write (TorchRL's lazy storages then allocate every row at once); a storage filled
    already (a resume) was checked when it was made."""
    from gats_rl.machine import check_room

    storage = buffer._storage  # (the storage's own capacity and state: the buffer has no public accessor)
    if getattr(storage, "initialized", True) or not len(batch):
        return
    row = batch[:1]
    per = row.bytes()
    if pixel_key is not None and ("next", pixel_key) in row.keys(True):
        # Stored compactly: the next stack is rebuilt from the stack and its newest frame.
        nxt = row["next", pixel_key]
        per += nxt[..., -1, :, :].numel() * nxt.element_size() - nxt.numel() * nxt.element_size()
    need = per * storage.max_size
    scratch = getattr(storage, "scratch_dir", None)
    if scratch is not None:
        check_room(need, key, value, where="disk", path=scratch, hint="use a smaller size")
    else:
        check_room(need, key, value, hint="use a smaller size, or buffer.storage: memmap (on disk)")


def plot_returns(episode_log, eval_log, path, title="") -> None:
    """Training episodes (dots and a running mean) and greedy evaluations against frames."""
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


def log_phase_timings(run: RunFolder, step: int) -> dict[str, float]:
    """Total seconds per phase timed with ``torchrl._utils.timeit`` (as the example trainers
    do), printed and logged under ``time/<phase>``; returns them."""
    from torchrl._utils import timeit

    timings = {k: v for k, v in timeit.todict(percall=False).items() if v > 0}
    for name, seconds in timings.items():
        run.log(f"time/{name}", seconds, step)
    print("time per phase:", ", ".join(f"{k} {v:.2f} s" for k, v in sorted(timings.items())))
    return timings


def default_run_dir(cfg: dict) -> Path:
    """``<logger.log_dir>/<logger.exp_name>-<date>-<time>``: a new run's folder when none is given."""
    lcfg = cfg["logger"]
    return Path(lcfg.get("log_dir", "runs")) / f"{lcfg.get('exp_name', 'dqn')}-{time.strftime('%Y%m%d-%H%M%S')}"


def train(cfg: dict, run_dir: str | Path | None = None, *, resume: bool = False, **kwargs) -> dict:
    """Builds a :class:`GATSTrainer` (DQN without a ``planner`` section) and trains it; returns its summary."""
    return GATSTrainer(cfg, run_dir or default_run_dir(cfg), resume=resume, **kwargs).train()
