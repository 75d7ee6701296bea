"""The config schema: every setting the trainers read, its type and its range, checked
once (:func:`validate_config`, called by :func:`gats_rl.config.load_config` and by each
trainer) so that a bad value fails at the start with a message naming the key, the
value and what is allowed, not deep in a run.

A spec per dotted key; sections (``optim``, ``collector``, ...) must be mappings.
Keys a config does not have are not checked (presets differ in their sections);
keys it has that the schema does not know are caught by the overrides' own check.

One home per setting: an entry wrapped in :class:`Setting` also carries the key's
default, the value the code uses when a config lacks the key, and what an absent key
means in an older checkpoint's config (``absent``, by default the same value: the
behaviour such a checkpoint was trained with). :func:`validate_config` writes the
defaults into every section a config has, so the code reads ``cfg[...]`` and never
repeats a default; :func:`absent_values` is what the resume check
(:func:`gats_rl.checkpoint.check_config_compatible`) fills into both configs.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["ConfigError", "validate_config", "SCHEMA", "Setting", "Number", "Choice", "Flag", "Text", "Items", "AnyOf",
           "defaults", "absent_values", "fill_missing", "with_defaults"]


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
class Name:
    """A name that becomes part of a file name: 1 to ``max_len`` characters, no path
    separator, no NUL, not ``.`` or ``..`` (a file system's limit is 255 bytes per name)."""

    max_len: int = 100

    def describe(self) -> str:
        return f"a name of 1 to {self.max_len} characters without '/' (it becomes part of a folder's name)"

    def ok(self, v: Any) -> bool:
        return (isinstance(v, str) and 0 < len(v) <= self.max_len and len(v.encode()) <= 200
                and not any(c in v for c in "/\\\0") and v not in (".", ".."))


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
class Mapping:
    """A non-empty mapping with string keys (a study agent's ``name`` and settings)."""

    def describe(self) -> str:
        return "a mapping"

    def ok(self, v: Any) -> bool:
        return isinstance(v, dict) and len(v) > 0 and all(isinstance(k, str) for k in v)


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


_SAME = object()


@dataclass(frozen=True)
class Setting:
    """A schema entry with a default: ``spec`` checks the value; ``default`` is what a
    config that lacks the key gets; ``absent`` is what the key's absence means in an
    older checkpoint (by default ``default``)."""

    spec: Any
    default: Any
    absent: Any = _SAME

    @property
    def absent_value(self) -> Any:
        return self.default if self.absent is _SAME else self.absent

    def describe(self) -> str:
        return self.spec.describe()

    def ok(self, v: Any) -> bool:
        return self.spec.ok(v)


def _d(spec, default, absent=_SAME) -> Setting:
    return Setting(spec, default, absent)


POS_INT, NONNEG_INT = Number(1, integer=True), Number(0, integer=True)
POS, PROB = Number(0, open_low=True), Number(0, 1)
LR = Number(0, open_low=True)

_WORLD_MODEL = {
    "model.generator_channels": Items(POS_INT), "model.generator_final_skip": _d(Flag(), False), "model.noise_dim": POS_INT,
    "model.action_seq_len": POS_INT, "model.critic_channels": Items(POS_INT), "model.critic_hidden": Items(POS_INT),
    "model.critic_power_iterations": POS_INT, "model.rp_num_cells": Items(POS_INT), "model.rp_hidden": Items(POS_INT),
    "loss.rollout_steps": POS_INT, "loss.lambda_l1": Number(0), "loss.lambda_l2": Number(0),
    "loss.lambda_adv": _d(Number(0), 1.0), "loss.detach_rollout": _d(Flag(), False),
    "model.generator_output": _d(Choice(("frame", "residual", "gated")), "frame"), "loss.change_weight": _d(Number(0), 1.0),
    "loss.change_threshold": _d(Number(0, 2), 0.05), "loss.pixel_clip": _d(Number(0, nullable=True), None),
    "loss.change_mask": _d(Choice(("target", "either")), "target"), "loss.ghost_weight": _d(Number(0, nullable=True), None),
    "loss.rp_class_weights": _d(Items(Number(0), nullable=True, min_len=3), None),
    "optim.generator.lr": LR, "optim.generator.weight_decay": Number(0),
    "optim.generator.betas": Items(Number(0, 1), min_len=2), "optim.reward_predictor.betas": Items(Number(0, 1), min_len=2),
    "optim.critic.lr": LR, "optim.critic.momentum": Number(0, 1), "optim.critic.weight_decay": Number(0),
    "optim.reward_predictor.lr": LR, "optim.reward_predictor.weight_decay": Number(0),
    "sampler.type": _d(Choice(("recency", "uniform")), "recency"), "sampler.half_life": _d(Number(0, open_low=True, nullable=True), None),
    "sampler.power": _d(Number(0, open_low=True, nullable=True), None), "sampler.uniform_mix": _d(PROB, 0.0),
    "batch_size": POS_INT, "rp_transitions": _d(Choice(("all", "first")), "all"),
    "rp_class_shares": _d(Items(Number(0), nullable=True, min_len=3), None), "rp_prior_correction": _d(Flag(), False), "autocast": _d(Choice((None, "bfloat16")), None),
    "memory_format": _d(Choice(("contiguous", "channels_last")), "contiguous"),
    "update_every": POS, "learning_starts": NONNEG_INT,
}

#: dotted key -> spec.
SCHEMA: dict[str, Any] = {
    "seed": _d(NONNEG_INT, 0), "device": _d(Text(nullable=True), None),
    "env.name": Text(), "env.num_envs": POS_INT, "env.action_encoding": Choice(("categorical", "one_hot")),
    "env.goldfish.width": Number(2, integer=True), "env.goldfish.height": Number(2, integer=True),
    "env.goldfish.step_cost": Number(0), "env.goldfish.max_steps": POS_INT,
    "env.goldfish.start": Items(NONNEG_INT, min_len=2), "env.goldfish.bucket": Items(NONNEG_INT, min_len=2),
    "env.goldfish.sharks": Items(Items(NONNEG_INT, min_len=2), nullable=True),
    "env.goldfish.observation": Choice(("unit", "raw")), "env.goldfish.reward_on": Choice(("arrival", "departure")),
    "env.goldfish.action_order": _d(Items(Choice(("up", "down", "left", "right")), min_len=4), ["up", "down", "left", "right"]),
    "env.atari.frame_skip": POS_INT, "env.atari.noop_max": NONNEG_INT, "env.atari.sticky_actions": PROB,
    "env.atari.action_set": Choice(("minimal", "reduced", "full")), "env.atari.fire_reset": Flag(),
    "env.atari.clip_rewards": Flag(), "env.atari.max_episode_frames": Number(1, integer=True, nullable=True),
    "env.atari.mode": Number(0, integer=True, nullable=True), "env.atari.difficulty": Number(0, integer=True, nullable=True),
    "env.atari.num_threads": Number(1, integer=True, nullable=True),
    "env.atari.pin_threads": Flag(),
    "network.type": Choice(("nature_cnn", "mlp")), "network.num_cells": Items(POS_INT),
    "network.activation": Choice(("relu", "tanh", "elu")), "network.in_key": Text(),
    "collector.total_frames": POS_INT, "collector.frames_per_batch": POS_INT,
    "collector.init_random_frames": _d(NONNEG_INT, 0), "collector.num_workers": _d(POS_INT, 1),
    "collector.backend": _d(Choice((None, "direct", "process", "ray")), None), "collector.sync_every": _d(POS_INT, 1),
    "collector.worker_threads": _d(Number(1, integer=True, nullable=True), 1), "collector.log_checksum": _d(Flag(), False),
    "collector.pin_workers": _d(Flag(), False),
    "collector.ray.address": _d(Text(nullable=True), None), "collector.ray.num_cpus": _d(Number(1, integer=True, nullable=True), None),
    "collector.ray.num_cpus_per_worker": _d(POS, 1), "collector.ray.include_dashboard": _d(Flag(), False),
    "collector.ray.memory_per_worker_gb": _d(POS, 2), "collector.ray.connect_timeout_s": _d(POS, 300),
    "exploration.eps_init": PROB, "exploration.eps_end": PROB, "exploration.annealing_frames": POS_INT,
    "exploration.eps": PROB,
    "buffer.size": AnyOf((POS_INT, Choice(("all",)))), "buffer.batch_size": POS_INT, "buffer.storage": _d(Choice(("tensor", "memmap")), "tensor"),
    "buffer.scratch_dir": _d(Text(nullable=True), None),
    "loss.gamma": Number(0, 1), "loss.double_dqn": _d(Flag(), False), "loss.loss_function": _d(Choice(("l1", "l2", "smooth_l1")), "smooth_l1"),
    "optim.name": Choice(("adam", "rmsprop", "sgd", "Adam", "RMSprop", "SGD")), "optim.lr": LR,
    "optim.momentum": Number(0, 1), "optim.alpha": Number(0, 1), "optim.eps": POS, "optim.centered": Flag(),
    "optim.weight_decay": Number(0),
    "updates.update_every": POS, "updates.learning_starts": NONNEG_INT,
    "updates.target_update": _d(Choice(("hard", "soft")), "hard"), "updates.target_update_interval": POS_INT,
    "updates.target_update_steps": POS_INT, "updates.tau": Number(0, 1, open_low=True),
    "updates.max_grad_norm": _d(Number(0, open_low=True, nullable=True), None),
    "eval.every_frames": _d(NONNEG_INT, 0), "eval.episodes": _d(POS_INT, 5), "eval.eps": _d(PROB, 0.0), "eval.max_steps": _d(POS_INT, 10_000),
    "logger.backend": _d(Choice((None, "csv", "tensorboard", "wandb", "mlflow")), "csv"), "logger.progress": _d(Flag(), True),
    "logger.log_dir": Text(), "logger.exp_name": Name(), "logger.log_interval": POS_INT,
    "logger.image_interval": NONNEG_INT, "logger.test_sequences": POS_INT, "logger.image_sequences": POS_INT,
    "checkpoint.every_frames": NONNEG_INT, "checkpoint.every_iterations": NONNEG_INT, "checkpoint.save_buffer": Flag(),
    "planner.depth": NONNEG_INT, "planner.model": _d(Choice(("exact", "gdm")), "exact"), "planner.start_frames": _d(NONNEG_INT, 0),
    "planner.chunk_size": _d(Number(1, integer=True, nullable=True), None), "planner.max_tree_bytes": _d(POS_INT, 2**30),
    "planner.model_dtype": _d(Choice((None, "bfloat16", "float16", "float32")), None),
    "dyna.enabled": _d(Flag(), False), "dyna.strategy": _d(Choice(("leaves", "random", "greedy_path", "eps_greedy_path", "geometric")), "leaves"),
    "dyna.num": _d(Number(1, integer=True, nullable=True), 4), "dyna.eps": _d(PROB, 0.1), "dyna.p": _d(Number(0, 1, open_low=True), 0.5),
    "dyna.buffer_size": _d(POS_INT, 100_000), "dyna.generated_fraction": _d(PROB, 0.5),
    "q_prime.enabled": _d(Flag(), False), "q_prime.lr": _d(LR, 1e-4), "q_prime.betas": _d(Items(Number(0, 1), min_len=2), [0.5, 0.999]),
    "planner.type": _d(Choice(("full", "uct")), "full"), "planner.uct.num_simulations": _d(POS_INT, 20),
    "planner.uct.max_depth": _d(NONNEG_INT, 10), "planner.uct.exploration": _d(Choice(("puct", "ucb", "ucb1")), "puct"),
    "planner.uct.c": _d(Number(0, nullable=True), None), "planner.uct.prior_temperature": _d(Number(0, open_low=True), 1.0),
    "planner.uct.backup": _d(Choice(("max", "mean")), "max"), "planner.uct.action_rule": _d(Choice(("max_value", "most_visited")), "max_value"),
    "planner.transposition_key": _d(Keys(), None), "optimism.enabled": _d(Flag(), False), "optimism.c": _d(Number(0), 1.0),
    "optimism.w_scale": _d(POS, 1.0),
    "train.iterations": POS_INT,
    "guard.max_abs_wasserstein": Number(0, open_low=True, nullable=True),
    "guard.max_abs_critic_loss": Number(0, open_low=True, nullable=True), "guard.max_rollbacks": NONNEG_INT,
    "guard.lr_factor": POS,
    "study.agents": Items(AnyOf((Text(), Mapping()))), "study.seeds": POS_INT, "study.steps": POS_INT, "study.eval_every": NONNEG_INT,
    "study.smooth": POS_INT, "study.workers": POS_INT,
    # Each process group's checkpoint (RUN/checkpoints/group-<i>.pt) every this many steps, and
    # always at the end (0: at the end only); `gats-rl goldfish --resume RUN` continues from it.
    "study.checkpoint_every": _d(NONNEG_INT, 250000), "study.engine": Choice(("auto", "compiled", "table", "tree")),
    "study.early_steps": Number(1, integer=True, nullable=True),
    # Beyond the paper: added to the Q network's output bias at initialisation (every member,
    # and the target it starts from), so the initial Q is the seed's Q + this; 0 = the paper's
    # init. A probe of issue 27: an optimistic initial Q goes with GATS's divergence.
    "study.init_q_offset": _d(Number(), 0.0),
    # The authors' notebook's differences from the study's form, one key each (docs/goldfish.md,
    # "The notebook's form"); the first value is the study's, the second the notebook's.
    "study.dtype": _d(Choice(("float32", "float64")), "float32"),
    "study.form.loss_reduction": _d(Choice(("mean", "sum")), "mean"),
    "study.form.replay": _d(Choice(("aligned", "notebook")), "aligned"),
    "study.form.target_init": _d(Choice(("copy", "independent")), "copy"),
    "study.form.planner_reward": _d(Choice(("model", "after_move")), "model"),
    "study.form.planner_terminal_stop": _d(Flag(), True),
    "study.form.planner_y_clamp": _d(Choice(("grid", "remaining_depth")), "grid"),
    "study.form.tie_break": _d(Choice(("first", "random")), "first"),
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
    naming the first bad key, its value and what is allowed. Then writes each
    :class:`Setting`'s default where ``cfg`` lacks the key (see :func:`fill_missing`).
    Returns ``cfg``."""
    if not isinstance(cfg, dict):
        raise ConfigError(f"a config must be a mapping of sections, got {type(cfg).__name__}")
    for key, spec in SCHEMA.items():
        found, value = _get(cfg, key)
        if found and not spec.ok(value):
            shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
            raise ConfigError(f"{key} = {shown} is not allowed: it must be {spec.describe()}")
    return fill_missing(cfg, defaults())


def defaults() -> dict:
    """dotted key -> default, for every schema entry that has one."""
    return {k: v.default for k, v in SCHEMA.items() if isinstance(v, Setting)}


def absent_values() -> dict:
    """dotted key -> what the key's absence means in an older checkpoint's config."""
    return {k: v.absent_value for k, v in SCHEMA.items() if isinstance(v, Setting)}


def with_defaults(section: str, values: dict) -> dict:
    """A copy of the section ``section`` (``"world_model"``) of a config, with the schema's
    defaults of the keys it lacks: for the parts that take one section, not a whole config."""
    return fill_missing({section: copy.deepcopy(values)}, defaults())[section]


#: Sections that only some configs of a section's job have (an Atari env's ``atari``):
#: their keys are filled only where the config has the section itself.
_OPTIONAL_SECTIONS = ("env.atari", "env.goldfish")


def fill_missing(cfg: dict, values: dict) -> dict:
    """Writes ``values`` (dotted key -> value) where ``cfg`` lacks the key, in place, and
    only under a top-level section ``cfg`` has (a DQN config gets no ``planner``;
    sections below it, such as ``planner.uct``, are created; top-level keys such as
    ``seed`` are always filled). Returns ``cfg``."""
    for dotted, value in values.items():
        *parents, leaf = dotted.split(".")
        if parents and not isinstance(cfg.get(parents[0]), dict):
            continue
        if any(dotted.startswith(opt + ".") for opt in _OPTIONAL_SECTIONS) and _get(cfg, ".".join(parents))[0] is False:
            continue
        node = cfg
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):  # a scalar where a section belongs: the check above named it
                break
        else:
            if leaf not in node:
                node[leaf] = copy.deepcopy(value)
    return cfg
