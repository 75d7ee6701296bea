"""Training the GATS world model (GDM + reward predictor) offline, from frames collected
to disk (``gats-rl gdm train``, see ``docs/gdm.md``).

:class:`GDMTrainer` runs :class:`~gats_rl.world_model.WorldModelLearner`'s update step
(the one the GATS loop uses online) on windows of a
:func:`~gats_rl.data.frames.collect_frames` folder, and adds what an offline run needs:
CSV logs, image grids, atomic checkpoints, resume, and a divergence guard that rolls
back to the last good state. Collection is in :mod:`gats_rl.data.frames`, evaluation
in :mod:`gats_rl.world_model.evaluate`.
"""

from __future__ import annotations

import contextlib
import copy
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from gats_rl.checkpoint import rng_state
from gats_rl.data.frames import load_frame_buffer
from gats_rl.data.samplers import gdm_batch_from_sequences, sample_sequences
from gats_rl.models import (
    frames_from_gdm,
    frames_to_gdm,
    gdm_rollout,
)
from gats_rl.schema import validate_config
from gats_rl.trainers.run import RunFolder, RunInterrupted, stop_on_sigint
from gats_rl.world_model.learner import WorldModelLearner
from gats_rl.world_model.plots import plot_training_curves, real_fake_grid

__all__ = ["GDMTrainer", "GDMDivergenceError", "train_gdm", "RESUMABLE_CHANGES"]

#: Settings that may change between a GDM checkpoint and its resumed run.
RESUMABLE_CHANGES = ("train.iterations", "logger", "checkpoint", "guard", "device")


class GDMDivergenceError(RuntimeError):
    """Raised when training diverged more often than ``guard.max_rollbacks`` allows."""



class GDMTrainer:
    """Trains the GDM and the RP on sequences from a :func:`collect_frames` folder.

    Each iteration is one :meth:`~gats_rl.world_model.WorldModelLearner.step` on
    ``world_model.batch_size`` windows (``world_model.sampler.type``: ``recency``, the
    paper's "more weight on recent samples", or ``uniform``); the networks, losses,
    optimisers and their checkpoint keys are the learner's (:attr:`learner`).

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
        self.cfg = validate_config(copy.deepcopy(cfg))
        self.run = RunFolder(run_dir, self.cfg, resume=resume, mutable=RESUMABLE_CHANGES, require_checkpoint=True)
        self.run_dir = self.run.path
        self.loss_hook = loss_hook
        state = self.run.state
        if state is not None:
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
        seed = self.run.seed()
        self.num_actions = int(self.meta["num_actions"])
        # The networks, losses, optimisers and update step of the online GATS loop.
        self.device = torch.device(self.cfg["device"] or "cpu")
        self.learner = WorldModelLearner(self.cfg["world_model"], self.num_actions, device=self.device)
        self.generator, self.critic, self.rp = self.learner.networks
        o = self.cfg["world_model"]["optim"]
        self._base_lrs = [float(o[k]["lr"]) for k in ("generator", "critic", "reward_predictor")]
        self.counters = {"iteration": 0, "rollbacks": 0, "lr_scale": 1.0, "wall_time": 0.0,
                         "last_good_iteration": 0}
        # The fixed test batch: same windows at every image/test log, and on resume.
        g = torch.Generator().manual_seed(seed + 1)
        n_test = int(self.cfg["logger"]["test_sequences"])
        self.test_batch = sample_sequences(self.test_buffer, n_test, self.learner.seq_len, generator=g).to(self.device)
        self.test_noise = torch.randn(n_test, self.learner.gdm_loss.rollout_steps, self.generator.noise_dim,
                                      generator=g).to(self.device)
        if state is not None:
            self._load_state(state)
            self.run.resumed_at(self.counters["iteration"])
        self.run.write_config()
        self.run.write_json("run.json", self._data_info())
        #: The last good state, in memory: what a rollback restores (see the class docstring).
        self.good = self.snapshot()

    # ------------------------------------------------------------------ state
    def _data_info(self) -> dict:
        return {"train": str(self.data_dir), "test": str(self.test_data_dir) if self.test_data_dir else None,
                "num_actions": self.num_actions, "action_names": list(self.meta["action_names"]),
                "game": self.meta["game"], "mode": self.meta["mode"], "difficulty": self.meta["difficulty"]}

    def snapshot(self) -> dict:
        """A deep copy of everything a rollback restores (the learner's networks and optimisers)."""
        snap = {k: copy.deepcopy(v.state_dict()) for k, v in self.learner.modules().items()}
        snap["iteration"] = self.counters["iteration"]
        return snap

    def init_weights_from(self, state: dict) -> None:
        """The generator's, critic's and RP's weights of another run's checkpoint ``state``
        (not its optimisers': a transfer starts a new optimisation); also the new last good
        state. An export without the critic (:func:`~gats_rl.world_model.export_world_model`)
        leaves this run's critic at its initialisation."""
        modules = self.learner.modules()
        for key in ("generator", "critic", "reward_predictor"):
            if key == "critic" and key not in state:
                continue
            modules[key].load_state_dict(state[key])
        self.good = self.snapshot()

    def restore(self, snap: dict) -> None:
        """Back to a :meth:`snapshot`."""
        for k, v in self.learner.modules().items():
            v.load_state_dict(copy.deepcopy(snap[k]))
        self.counters["iteration"] = snap["iteration"]

    def state_dict(self) -> dict:
        return {"config": self.cfg, "data": self._data_info(), "counters": dict(self.counters), "rng": rng_state(),
                **{k: v.state_dict() for k, v in self.learner.modules().items()}}

    def _load_state(self, state: dict) -> None:
        for k, v in self.learner.modules().items():
            v.load_state_dict(state[k])
        self.counters.update(state["counters"])
        # The learning rates the guard has reached (a checkpoint written after the last
        # rollback holds the optimisers of the last good state, with the older rates).
        self._apply_lr_scale()

    def save(self) -> None:
        self.run.save(self.state_dict())

    # ------------------------------------------------------------------ logging
    def _log(self, values: dict, step: int) -> None:
        for name, value in values.items():
            self.run.log(name, value, step)

    def _say(self, msg: str, bar=None) -> None:
        (bar.write if bar is not None else print)(msg)
        with open(self.run_dir / "events.log", "a") as f:
            f.write(msg + "\n")

    # ------------------------------------------------------------------ one step
    def _check(self, out: TensorDict, rp_out: TensorDict) -> str | None:
        """Why this iteration's losses count as divergence, or None."""
        reason = WorldModelLearner.finite(out, rp_out)
        if reason is not None:
            return reason
        g = self.cfg["guard"]
        w, c = abs(float(out["wasserstein"].detach())), abs(float(out["loss_critic"].detach()))
        if g.get("max_abs_wasserstein") is not None and w > float(g["max_abs_wasserstein"]):
            return f"|wasserstein| = {w:.4g} > guard.max_abs_wasserstein = {g['max_abs_wasserstein']}"
        if g.get("max_abs_critic_loss") is not None and c > float(g["max_abs_critic_loss"]):
            return f"|loss_critic| = {c:.4g} > guard.max_abs_critic_loss = {g['max_abs_critic_loss']}"
        return None

    def train_step(self) -> tuple[TensorDict, TensorDict, str | None]:
        """One iteration: the learner's step with the divergence guard as its check;
        returns ``(gdm_out, rp_out, divergence_reason)``. Nothing is stepped when
        ``divergence_reason`` is not None."""
        it = self.counters["iteration"]
        hook = (lambda out: self.loss_hook(it, out)) if self.loss_hook is not None else None
        return self.learner.step(self.learner.sample(self.buffer), rp_transitions=self.learner.sample_rp(self.buffer),
                                 check=self._check, hook=hook)

    def _rollback(self, reason: str, bar=None) -> None:
        it = self.counters["iteration"]
        self.counters["rollbacks"] += 1
        n, limit = self.counters["rollbacks"], int(self.cfg["guard"]["max_rollbacks"])
        self.restore(self.good)
        self.counters["lr_scale"] *= float(self.cfg["guard"].get("lr_factor", 1.0))
        self._apply_lr_scale()
        self._log({"guard/rollback": n, "guard/diverged_at": it}, it)
        good = self.good["iteration"]
        where = f"the last good checkpoint (iteration {good})" if good else "the initial state (iteration 0)"
        msg = f"divergence at iteration {it}: {reason}; rolled back to {where}, rollback {n}/{limit}"
        self._say(msg, bar)
        if n > limit:
            self.save_if_any()
            raise GDMDivergenceError(f"training diverged {n} times (guard.max_rollbacks = {limit}); last: {reason}. "
                                     f"The last good state (iteration {self.good['iteration']}) is in "
                                     f"{self.run_dir / 'checkpoint.pt'}. Lower the learning rates or raise the "
                                     f"guard thresholds.")

    def _apply_lr_scale(self) -> None:
        # From the configured rates, not the restored ones: a snapshot may predate
        # earlier rollbacks.
        for opt, base in zip(self.learner.optimizers, self._base_lrs):
            for group in opt.param_groups:
                group["lr"] = base * self.counters["lr_scale"]

    def save_if_any(self) -> None:
        """Writes the last good state as the checkpoint (models as they were then)."""
        cur = self.snapshot()
        self.restore(self.good)
        self.save()
        self.restore(cur)

    # ------------------------------------------------------------------ test / images
    @torch.no_grad()
    def test_metrics(self) -> dict:
        """L1/L2 of a ``k``-step rollout (eval mode, fixed noise) on the fixed test batch,
        the copy-last-frame L2, and the RP's mistakes per 1000 on its transitions."""
        self.learner.eval()
        batch = gdm_batch_from_sequences(self.test_batch, history=self.learner.history)
        fake, target, last = self._rollout_test(batch)
        rp = self.learner.rp_loss(self.learner.rp_batch(self.test_batch))
        # On what moves: pixels whose true value changes from the real frame before it.
        frames = frames_to_gdm(batch["pixels_seq"])
        nf, k = self.generator.frames, target.shape[1]
        truly = (target - frames[:, nf - 1:nf - 1 + k]).abs() > self.learner.gdm_loss.change_threshold
        n = truly.sum().clamp(min=1)
        return {"test/l1": (fake - target).abs().mean(), "test/l2": (fake - target).pow(2).mean(),
                "test/l1_copy_last": (last - target).abs().mean(), "test/l2_copy_last": (last - target).pow(2).mean(),
                "test/l2_changed": ((fake - target).pow(2) * truly).sum() / n,
                "test/l2_changed_copy_last": ((last - target).pow(2) * truly).sum() / n,
                "test/rp_mistakes_per_1000": rp["mistakes_per_1000"]}

    def _rollout_test(self, batch):
        nf, k, hist = self.generator.frames, self.learner.gdm_loss.rollout_steps, self.learner.history
        frames = frames_to_gdm(batch["pixels_seq"])
        acts = batch["action_seq"]
        past = acts[:, :hist] if hist else None
        fake = gdm_rollout(self.generator, frames[:, :nf], acts[:, hist:hist + k],
                           noise=self.test_noise, past_actions=past)
        return fake, frames[:, nf:nf + k], frames[:, nf - 1:nf]

    @torch.no_grad()
    def write_images(self) -> Path:
        self.learner.eval()
        batch = gdm_batch_from_sequences(self.test_batch, history=self.learner.history)
        fake, target, _ = self._rollout_test(batch)
        n = min(int(self.cfg["logger"]["image_sequences"]), fake.shape[0])
        path = self.run_dir / "images" / f"iter_{self.counters['iteration']:07d}.png"
        real_fake_grid(frames_from_gdm(target[:n]).cpu(), frames_from_gdm(fake[:n]).cpu(), path,
                        title=f"iteration {self.counters['iteration']}: real (top) / generated (bottom)")
        return path

    # ------------------------------------------------------------------ loop
    def train(self) -> dict:
        cfg = self.cfg
        total = int(cfg["train"]["iterations"])
        lg = cfg["logger"]
        log_every, img_every = int(lg["log_interval"]), int(lg["image_interval"] or 0)
        ckpt_every = int(cfg["checkpoint"]["every_iterations"] or 0)
        bar = tqdm(total=total, initial=self.counters["iteration"], unit="it", desc="gdm", dynamic_ncols=True,
                   disable=not lg.get("progress", True), mininterval=0.1 if sys.stderr.isatty() else 30.0)
        acc: dict[str, list[float]] = {}
        t0, wall0 = time.time(), self.counters["wall_time"]
        scope = contextlib.ExitStack()
        try:
            stop = scope.enter_context(stop_on_sigint())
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
                for key in ("loss_generator", "loss_critic", "l1", "l2", "wasserstein", "l2_copy_last", "l2_changed",
                            "l2_changed_copy_last"):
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
                    if self.cfg["logger"]["backend"] == "csv":
                        plot_training_curves(self.run_dir)
                    self.save()
                    self.good = self.snapshot()
                    self.counters["last_good_iteration"] = it
                if stop.asked:  # SIGINT: a checkpoint at this iteration's end, then stop
                    self.save()
                    raise RunInterrupted(self.run_dir, f"iteration {it:,}")
        finally:
            scope.close()
            bar.close()
        summary = self.summary()
        self.run.write_json("summary.json", summary, ("run_dir", "data", "test_data"))
        return summary

    def summary(self) -> dict:
        return {**self.counters, "run_dir": str(self.run_dir), "data": str(self.data_dir),
                "test_data": str(self.test_data_dir) if self.test_data_dir else None}


def train_gdm(cfg: dict, run_dir: str | Path, data_dir=None, test_data_dir=None, *, resume: bool = False,
              **kwargs) -> dict:
    """Builds a :class:`GDMTrainer` and trains it; returns its summary."""
    return GDMTrainer(cfg, run_dir, data_dir, test_data_dir, resume=resume, **kwargs).train()
