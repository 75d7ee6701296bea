"""The config schema: every setting the trainers read, its type and its range, checked
once (:func:`validate_config`, called by :func:`gats_rl.config.load_config` and by each
trainer) so that a bad value fails at the start with a message naming the key, the
value and what is allowed, not deep in a run.

A spec per dotted key; sections (``optim``, ``collector``, ...) must be mappings.
Keys a config does not have are not checked (presets differ in their sections);
keys it has that the schema does not know are caught by the overrides' own check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["ConfigError", "validate_config", "SCHEMA", "Number", "Choice", "Flag", "Text", "Items", "AnyOf"]


class ConfigError(ValueError):
    """A setting of the wrong type or out of range."""


@dataclass(frozen=True)
class Number:
    """An int (``integer=True``) or float in ``[low, high]`` (``open_low``: ``> low``); ``null`` allowed with ``nullable``."""

    low: float | None = None
    high: float | None = None
    integer: bool = False
    open_low: bool = False
    nullable: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.open_low else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"<= {self.high:g}")
        return kind + (" " + " and ".join(parts) if parts else "") + (", or null" if self.nullable else "")

    def ok(self, v: Any) -> bool:
        if v is None:
            return self.nullable
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if self.integer and not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
            return False
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if self.low is not None and (v <= self.low if self.open_low else v < self.low):
            return False
        return self.high is None or v <= self.high


@dataclass(frozen=True)
class Choice:
    options: tuple

    def describe(self) -> str:
        return "one of " + ", ".join("null" if o is None else repr(o) for o in self.options)

    def ok(self, v: Any) -> bool:
        return v in self.options


@dataclass(frozen=True)
class Flag:
    def describe(self) -> str:
        return "true or false"

    def ok(self, v: Any) -> bool:
        return isinstance(v, bool)


@dataclass(frozen=True)
class Text:
    nullable: bool = False

    def describe(self) -> str:
        return "a string" + (" or null" if self.nullable else "")

    def ok(self, v: Any) -> bool:
        return (v is None and self.nullable) or (isinstance(v, str) and v != "")


@dataclass(frozen=True)
class Items:
    """A non-empty list whose items satisfy ``item`` (or null with ``nullable``)."""

    item: Any
    nullable: bool = False
    min_len: int = 1

    def describe(self) -> str:
        return f"a list of at least {self.min_len} item(s), each {self.item.describe()}" + (" (or null)" if self.nullable else "")

    def ok(self, v: Any) -> bool:
        if v is None:
            return self.nullable
        return isinstance(v, list) and len(v) >= self.min_len and all(self.item.ok(x) for x in v)


@dataclass(frozen=True)
class Keys:
    """A tensordict key, a list of them, or null."""

    def describe(self) -> str:
        return "a key (string), a list of keys, or null"

    def ok(self, v: Any) -> bool:
        return v is None or (isinstance(v, str) and v != "") or (
            isinstance(v, list) and len(v) > 0 and all(isinstance(k, str) and k for k in v))


@dataclass(frozen=True)
class AnyOf:
    """A value any of ``specs`` allows."""

    specs: tuple

    def describe(self) -> str:
        return " or ".join(spec.describe() for spec in self.specs)

    def ok(self, v: Any) -> bool:
        return any(spec.ok(v) for spec in self.specs)


POS_INT, NONNEG_INT = Number(1, integer=True), Number(0, integer=True)
POS, PROB = Number(0, open_low=True), Number(0, 1)
LR = Number(0, open_low=True)

_WORLD_MODEL = {
    "model.generator_channels": Items(POS_INT), "model.generator_final_skip": Flag(), "model.noise_dim": POS_INT,
    "model.action_seq_len": POS_INT, "model.critic_channels": Items(POS_INT), "model.critic_hidden": Items(POS_INT),
    "model.critic_power_iterations": POS_INT, "model.rp_num_cells": Items(POS_INT), "model.rp_hidden": Items(POS_INT),
    "loss.rollout_steps": POS_INT, "loss.lambda_l1": Number(0), "loss.lambda_l2": Number(0),
    "loss.lambda_adv": Number(0), "loss.detach_rollout": Flag(),
    "model.generator_output": Choice(("frame", "residual")), "loss.change_weight": Number(0),
    "loss.change_threshold": Number(0, 2), "loss.pixel_clip": Number(0, nullable=True),
    "loss.change_mask": Choice(("target", "either")), "loss.ghost_weight": Number(0, nullable=True),
    "loss.rp_class_weights": Items(Number(0), nullable=True, min_len=3),
    "optim.generator.lr": LR, "optim.generator.weight_decay": Number(0),
    "optim.generator.betas": Items(Number(0, 1), min_len=2), "optim.reward_predictor.betas": Items(Number(0, 1), min_len=2),
    "optim.critic.lr": LR, "optim.critic.momentum": Number(0, 1), "optim.critic.weight_decay": Number(0),
    "optim.reward_predictor.lr": LR, "optim.reward_predictor.weight_decay": Number(0),
    "sampler.type": Choice(("recency", "uniform")), "sampler.half_life": Number(0, open_low=True, nullable=True),
    "sampler.power": Number(0, open_low=True, nullable=True), "sampler.uniform_mix": PROB,
    "batch_size": POS_INT, "rp_transitions": Choice(("all", "first")),
    "rp_class_shares": Items(Number(0), nullable=True, min_len=3), "rp_prior_correction": Flag(), "autocast": Choice((None, "bfloat16")),
    "update_every": POS, "learning_starts": NONNEG_INT,
}

#: dotted key -> spec.
SCHEMA: dict[str, Any] = {
    "seed": NONNEG_INT, "device": Text(nullable=True),
    "env.name": Text(), "env.num_envs": POS_INT, "env.action_encoding": Choice(("categorical", "one_hot")),
    "env.goldfish.width": Number(2, integer=True), "env.goldfish.height": Number(2, integer=True),
    "env.goldfish.step_cost": Number(0), "env.goldfish.max_steps": POS_INT,
    "env.goldfish.start": Items(NONNEG_INT, min_len=2), "env.goldfish.bucket": Items(NONNEG_INT, min_len=2),
    "env.goldfish.sharks": Items(Items(NONNEG_INT, min_len=2), nullable=True),
    "env.goldfish.observation": Choice(("unit", "raw")), "env.goldfish.reward_on": Choice(("arrival", "departure")),
    "env.atari.frame_skip": POS_INT, "env.atari.noop_max": NONNEG_INT, "env.atari.sticky_actions": PROB,
    "env.atari.action_set": Choice(("minimal", "reduced", "full")), "env.atari.fire_reset": Flag(),
    "env.atari.clip_rewards": Flag(), "env.atari.max_episode_frames": Number(1, integer=True, nullable=True),
    "env.atari.mode": Number(0, integer=True, nullable=True), "env.atari.difficulty": Number(0, integer=True, nullable=True),
    "env.atari.num_threads": Number(1, integer=True, nullable=True),
    "env.atari.pin_threads": Flag(),
    "network.type": Choice(("nature_cnn", "mlp")), "network.num_cells": Items(POS_INT),
    "network.activation": Choice(("relu", "tanh", "elu")), "network.in_key": Text(),
    "collector.total_frames": POS_INT, "collector.frames_per_batch": POS_INT,
    "collector.init_random_frames": NONNEG_INT, "collector.num_workers": POS_INT,
    "collector.backend": Choice((None, "direct", "process", "ray")), "collector.sync_every": POS_INT,
    "collector.worker_threads": Number(1, integer=True, nullable=True), "collector.log_checksum": Flag(),
    "collector.pin_workers": Flag(),
    "collector.ray.address": Text(nullable=True), "collector.ray.num_cpus": Number(1, integer=True, nullable=True),
    "collector.ray.num_cpus_per_worker": POS, "collector.ray.include_dashboard": Flag(),
    "collector.ray.memory_per_worker_gb": POS, "collector.ray.connect_timeout_s": POS,
    "exploration.eps_init": PROB, "exploration.eps_end": PROB, "exploration.annealing_frames": POS_INT,
    "exploration.eps": PROB,
    "buffer.size": AnyOf((POS_INT, Choice(("all",)))), "buffer.batch_size": POS_INT, "buffer.storage": Choice(("tensor", "memmap")),
    "buffer.scratch_dir": Text(nullable=True),
    "loss.gamma": Number(0, 1), "loss.double_dqn": Flag(), "loss.loss_function": Choice(("l1", "l2", "smooth_l1")),
    "optim.name": Choice(("adam", "rmsprop", "sgd", "Adam", "RMSprop", "SGD")), "optim.lr": LR,
    "optim.momentum": Number(0, 1), "optim.alpha": Number(0, 1), "optim.eps": POS, "optim.centered": Flag(),
    "optim.weight_decay": Number(0),
    "updates.update_every": POS, "updates.learning_starts": NONNEG_INT,
    "updates.target_update": Choice(("hard", "soft")), "updates.target_update_interval": POS_INT,
    "updates.target_update_steps": POS_INT, "updates.tau": Number(0, 1, open_low=True),
    "updates.max_grad_norm": Number(0, open_low=True, nullable=True),
    "eval.every_frames": NONNEG_INT, "eval.episodes": POS_INT, "eval.eps": PROB, "eval.max_steps": POS_INT,
    "logger.backend": Choice((None, "csv", "tensorboard", "wandb", "mlflow")), "logger.progress": Flag(),
    "logger.log_dir": Text(), "logger.exp_name": Text(), "logger.log_interval": POS_INT,
    "logger.image_interval": NONNEG_INT, "logger.test_sequences": POS_INT, "logger.image_sequences": POS_INT,
    "checkpoint.every_frames": NONNEG_INT, "checkpoint.every_iterations": NONNEG_INT, "checkpoint.save_buffer": Flag(),
    "planner.depth": NONNEG_INT, "planner.model": Choice(("exact", "gdm")), "planner.start_frames": NONNEG_INT,
    "planner.chunk_size": Number(1, integer=True, nullable=True), "planner.max_tree_bytes": POS_INT,
    "planner.model_dtype": Choice((None, "bfloat16", "float16", "float32")),
    "dyna.enabled": Flag(), "dyna.strategy": Choice(("leaves", "random", "greedy_path", "eps_greedy_path", "geometric")),
    "dyna.num": Number(1, integer=True, nullable=True), "dyna.eps": PROB, "dyna.p": Number(0, 1, open_low=True),
    "dyna.buffer_size": POS_INT, "dyna.generated_fraction": PROB,
    "q_prime.enabled": Flag(), "q_prime.lr": LR, "q_prime.betas": Items(Number(0, 1), min_len=2),
    "planner.type": Choice(("full", "uct")), "planner.uct.num_simulations": POS_INT,
    "planner.uct.max_depth": NONNEG_INT, "planner.uct.exploration": Choice(("puct", "ucb", "ucb1")),
    "planner.uct.c": Number(0, nullable=True), "planner.uct.prior_temperature": Number(0, open_low=True),
    "planner.uct.backup": Choice(("max", "mean")), "planner.uct.action_rule": Choice(("max_value", "most_visited")),
    "planner.transposition_key": Keys(), "optimism.enabled": Flag(), "optimism.c": Number(0),
    "optimism.w_scale": POS,
    "train.iterations": POS_INT,
    "guard.max_abs_wasserstein": Number(0, open_low=True, nullable=True),
    "guard.max_abs_critic_loss": Number(0, open_low=True, nullable=True), "guard.max_rollbacks": NONNEG_INT,
    "guard.lr_factor": POS,
    "study.agents": Items(Text()), "study.seeds": POS_INT, "study.steps": POS_INT, "study.eval_every": NONNEG_INT,
    "study.smooth": POS_INT, "study.workers": POS_INT, "study.engine": Choice(("table", "tree")),
    "study.early_steps": Number(1, integer=True, nullable=True),
    "study.uct.exploration": Choice(("puct", "ucb", "ucb1")), "study.uct.c": Number(0, nullable=True),
    "study.uct.prior_temperature": Number(0, open_low=True), "study.uct.backup": Choice(("max", "mean")),
    "study.uct.action_rule": Choice(("max_value", "most_visited")),
    **{f"world_model.{k}": v for k, v in _WORLD_MODEL.items()},
}


def _get(cfg: dict, dotted: str):
    node: Any = cfg
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict):
            raise ConfigError(f"{'.'.join(parts[:i])} must be a mapping (a section of settings), got {node!r}")
        if part not in node:
            return False, None
        node = node[part]
    return True, node


def validate_config(cfg: dict) -> dict:
    """Checks every setting of ``cfg`` the schema knows; raises :class:`ConfigError`
    naming the first bad key, its value and what is allowed. Returns ``cfg``."""
    if not isinstance(cfg, dict):
        raise ConfigError(f"a config must be a mapping of sections, got {type(cfg).__name__}")
    for key, spec in SCHEMA.items():
        found, value = _get(cfg, key)
        if found and not spec.ok(value):
            raise ConfigError(f"{key} = {value!r} is not allowed: it must be {spec.describe()}")
    return cfg
