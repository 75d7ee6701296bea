"""The GATS world model's learner: GDM + critic + RP with their losses and optimisers,
and the ONE update step that both ``gats-rl gdm train`` (offline, :class:`~gats_rl.trainers.gdm.GDMTrainer`)
and the GATS loop (online, :class:`~gats_rl.trainers.gats.GATSTrainer`) use."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDictBase

from gats_rl.checkpoint import (
    atomic_save,
    load_checkpoint,
)
from gats_rl.config import migrate_config
from gats_rl.data.samplers import (
    RewardClassSampler,
    gdm_batch_from_sequences,
    sample_reward_classes,
    sample_sequences,
)
from gats_rl.envs.gdm_env import GATSWorldModelEnv
from gats_rl.models import (
    GDMCritic,
    GDMGenerator,
    RewardPredictor,
    make_gdm_generator_module,
    make_reward_predictor_module,
)
from gats_rl.objectives import (
    GDMLoss,
    RewardPredictorLoss,
    make_gdm_optimizers,
    make_reward_predictor_optimizer,
)
from gats_rl.schema import with_defaults

__all__ = ["WorldModelLearner", "build_world_model", "load_world_model", "world_model_env", "export_world_model", "EXPORT_KIND",
           "autocast_context", "AUTOCAST_DTYPES", "cpu_has_native_bf16"]


def world_model_env(generator: GDMGenerator, reward_predictor: RewardPredictor, action_spec,
                    device: torch.device | str = "cpu") -> GATSWorldModelEnv:
    """A generator and an RP as the planner's model env for ``action_spec``'s actions: the
    generator reads ``"pixels"``/``"action"`` and writes ``"next_frame"``, the RP reads the
    three (the form every GATS planner and ``gdm tree-error`` search on)."""
    n = int(action_spec.space.n)
    gen = make_gdm_generator_module(n, generator=generator)
    rp = make_reward_predictor_module(n, predictor=reward_predictor, in_keys=("pixels", "action", "next_frame"))
    return GATSWorldModelEnv(gen, rp, action_spec, device=device)


def build_world_model(cfg: dict, num_actions: int) -> tuple[GDMGenerator, GDMCritic, RewardPredictor]:
    """The generator, critic and RP described by ``cfg["model"]`` of a ``world_model`` section."""
    m = with_defaults("world_model", cfg)["model"]
    gen = GDMGenerator(num_actions, noise_dim=int(m["noise_dim"]), action_seq_len=int(m["action_seq_len"]),
                       channels=tuple(m["generator_channels"]), final_skip=bool(m["generator_final_skip"]),
                       output=m["generator_output"])
    critic = GDMCritic(num_actions, action_seq_len=int(m["action_seq_len"]), channels=tuple(m["critic_channels"]),
                       hidden=tuple(m["critic_hidden"]), n_power_iterations=int(m["critic_power_iterations"]))
    rp = RewardPredictor(num_actions, num_cells=tuple(m["rp_num_cells"]), hidden=tuple(m["rp_hidden"]))
    return gen, critic, rp


def load_world_model(run_dir: str | Path):
    """``(generator, critic, rp, checkpoint)`` of a :class:`GDMTrainer` run (or of a
    :func:`export_world_model` folder), in eval mode. An export without the critic gives a
    freshly initialised one (``checkpoint["critic"]`` is then absent)."""
    run = Path(run_dir)
    path = run / "checkpoint.pt"
    if not path.exists():
        raise ValueError(f"{str(run)!r} holds no checkpoint.pt (a `gats-rl gdm train` run dir or a "
                         f"`gats-rl gdm export` folder)")
    state = load_checkpoint(path)
    if state.get("kind") not in (None, EXPORT_KIND) or "generator" not in state:
        raise ValueError(f"{path} is not a GDM run's checkpoint (kind {state.get('kind')!r})")
    state["config"] = migrate_config(state["config"])
    gen, critic, rp = build_world_model(state["config"]["world_model"], int(state["data"]["num_actions"]))
    gen.load_state_dict(state["generator"])
    if "critic" in state:
        critic.load_state_dict(state["critic"])
    rp.load_state_dict(state["reward_predictor"])
    for net in (gen, critic, rp):
        net.eval()
    return gen, critic, rp, state


#: ``kind`` of an :func:`export_world_model` checkpoint.
EXPORT_KIND = "gdm_weights"


def export_world_model(run_dir: str | Path, out_dir: str | Path, *, critic: bool = False) -> Path:
    """The weights of a ``gats-rl gdm train`` run as a small folder others can start from:
    ``out_dir/checkpoint.pt`` (atomic; the generator's and RP's weights, the critic's with
    ``critic``, the config, the data's description without its paths, the counters; no
    optimiser state, no random streams) and ``out_dir/config.yaml``. ``gdm eval``,
    ``gdm rollouts``, ``gdm tree-error`` and the domain-transfer example's ``source.run``
    read it like a run folder. Returns the checkpoint's path."""
    import yaml

    run = Path(run_dir)
    state = load_checkpoint(run / "checkpoint.pt") if (run / "checkpoint.pt").exists() else None
    if state is None or "generator" not in state:
        raise ValueError(f"{str(run)!r} holds no GDM checkpoint.pt (a `gats-rl gdm train` run dir)")
    data = {k: v for k, v in state["data"].items() if k not in ("train", "test")}
    out = {"kind": EXPORT_KIND, "config": state["config"], "data": data, "counters": dict(state["counters"]),
           "generator": state["generator"], "reward_predictor": state["reward_predictor"]}
    if critic:
        out["critic"] = state["critic"]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_save(out, out_dir / "checkpoint.pt")
    (out_dir / "config.yaml").write_text(yaml.safe_dump(state["config"], sort_keys=False))
    return out_dir / "checkpoint.pt"


# float16 is left out: without a GradScaler its gradients underflow.
AUTOCAST_DTYPES = ("bfloat16",)


def cpu_has_native_bf16() -> bool:
    """Whether this CPU does bf16 matrix work in hardware (AMX tiles or AVX-512 BF16).

    Without either (e.g. an AVX2-only AMD EPYC), oneDNN emulates bf16 and a GDM training step
    under bf16 autocast was measured 18x slower than float32 (``docs/benchmarks.md``).
    torch exposes the check only as private helpers, hence the guarded lookups."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(bool(check()) for check in checks if check is not None)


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
    """GDM + critic + RP with their losses and optimisers, and the one update step of
    the world model.

    ``cfg`` is a preset's ``world_model`` section (``configs/world_model/pong.yaml``):
    ``model``, ``loss``, ``optim``, ``sampler`` (``recency`` | ``uniform``),
    ``batch_size``, ``rp_transitions`` (``all`` | ``first``), ``rp_class_shares`` (``null``:
    the RP trains on the windows' transitions, as in the paper; ``[s_neg, s_zero, s_pos]``:
    on as many transitions of its own, drawn with those shares of the reward classes by
    :class:`~gats_rl.data.RewardClassSampler`), ``rp_prior_correction`` (with shares: the
    RP's loss adds the resampling's log prior ratio to its logits, so its predictions keep
    the data's class priors), ``autocast`` (``null`` or ``bfloat16``:
    the losses' forward runs under ``torch.autocast``) and ``memory_format``
    (``contiguous`` | ``channels_last``: the networks' weight layout; the same arithmetic).

    * :meth:`sample` draws ``batch_size`` windows of ``rollout_steps + action_seq_len - 1``
      consecutive transitions from a replay buffer that holds one env's transitions in
      time order with ``("next", "done")`` (windows never cross an episode end).
    * :meth:`step` is the update: GDM loss (:class:`~gats_rl.objectives.GDMLoss`, reads
      ``"pixels_seq"``, ``"action_seq"``) and RP loss (reads ``"pixels"``, ``"action"``,
      ``("next", "pixels")``, ``("next", "reward")`` of the windows' transitions), a
      check that may veto the step, one backward, and Adam (generator), SGD (critic),
      Adam (RP). ``gats-rl gdm train`` calls it with its divergence guard as the check.
    * :meth:`update` = :meth:`sample` + :meth:`step`, for the GATS loop.
    * :meth:`make_env` wraps the current networks as a :class:`GATSWorldModelEnv`. The
      networks plan in eval mode; they are in train mode only inside :meth:`step`.

    :meth:`modules` names the networks and optimisers with one key layout, the same in a
    GDM run's checkpoint and under ``"world_model"`` in a GATS run's: ``generator``,
    ``critic``, ``reward_predictor``, ``opt_generator``, ``opt_critic``,
    ``opt_reward_predictor`` (:meth:`state_dict` adds ``updates``, the online count; an
    offline run counts iterations instead).
    """

    #: The checkpoint key of each network and optimiser.
    STATE_KEYS = ("generator", "critic", "reward_predictor", "opt_generator", "opt_critic", "opt_reward_predictor")
    #: Keys of GATS checkpoints written before the layout was shared, and their current names.
    LEGACY_KEYS = {"rp": "reward_predictor", "opt_g": "opt_generator", "opt_c": "opt_critic",
                   "opt_rp": "opt_reward_predictor"}

    def __init__(self, cfg: dict, num_actions: int, *, device: torch.device | str = "cpu"):
        self.cfg = with_defaults("world_model", cfg)  # (a copy)
        self.num_actions = num_actions
        self.device = torch.device(device)
        self.autocast = self.cfg["autocast"]
        autocast_context(self.autocast, self.device)  # validates the name
        if self.autocast == "bfloat16" and self.device.type == "cpu" and not cpu_has_native_bf16():
            warnings.warn(
                f"world_model.autocast=bfloat16 on a CPU without AMX or AVX-512 BF16 "
                f"(torch reports {torch.backends.cpu.get_cpu_capability()}): bf16 is emulated there and a GDM "
                "step was measured 18x slower than float32; set world_model.autocast=null",
                RuntimeWarning, stacklevel=2)
        kind = self.cfg["sampler"]["type"]
        if kind not in ("recency", "uniform"):
            raise ValueError(f"sampler.type must be 'recency' or 'uniform', got {kind!r}")
        which = self.cfg["rp_transitions"]
        if which not in ("all", "first"):
            raise ValueError(f"rp_transitions must be 'all' or 'first', got {which!r}")
        shares = self.cfg["rp_class_shares"]
        # Validated here, by the sampler that will use them.
        self.rp_class_shares = None if shares is None else RewardClassSampler(shares).shares.tolist()
        layout = self.cfg["memory_format"]
        if layout not in ("contiguous", "channels_last"):
            raise ValueError(f"memory_format must be 'contiguous' or 'channels_last', got {layout!r}")
        self.generator, self.critic, self.reward_predictor = (
            m.to(device, memory_format=getattr(torch, f"{layout}_format" if layout == "contiguous" else layout))
            for m in build_world_model(self.cfg, num_actions))
        lcfg, o = self.cfg["loss"], self.cfg["optim"]
        if lcfg["change_mask"] == "either" and lcfg["ghost_weight"] is not None:
            # The Pong preset sets ghost_weight, so `change_mask=either` alone would meet
            # GDMLoss's library-level error; say which keys to type instead.
            raise ValueError(f"world_model.loss.change_mask=either weighs a ghost change as change_weight, and "
                             f"world_model.loss.ghost_weight={lcfg['ghost_weight']} weighs it too: add "
                             "world_model.loss.ghost_weight=null (or keep change_mask=target and set ghost_weight)")
        self.gdm_loss = GDMLoss(self.generator, self.critic, rollout_steps=int(lcfg["rollout_steps"]),
                                lambda_l1=float(lcfg["lambda_l1"]), lambda_l2=float(lcfg["lambda_l2"]),
                                lambda_adv=float(lcfg["lambda_adv"]),
                                detach_rollout=bool(lcfg["detach_rollout"]),
                                change_weight=float(lcfg["change_weight"]),
                                change_threshold=float(lcfg["change_threshold"]),
                                change_mask=str(lcfg["change_mask"]),
                                ghost_weight=lcfg["ghost_weight"],
                                pixel_clip=lcfg["pixel_clip"])
        self.rp_loss = RewardPredictorLoss(self.reward_predictor, class_weights=lcfg["rp_class_weights"]).to(device)
        self.opt_generator, self.opt_critic = make_gdm_optimizers(
            self.generator, self.critic,
            generator_lr=float(o["generator"]["lr"]), generator_betas=tuple(o["generator"]["betas"]),
            generator_weight_decay=float(o["generator"]["weight_decay"]),
            critic_lr=float(o["critic"]["lr"]), critic_momentum=float(o["critic"]["momentum"]),
            critic_weight_decay=float(o["critic"]["weight_decay"]))
        self.opt_reward_predictor = make_reward_predictor_optimizer(
            self.reward_predictor, lr=float(o["reward_predictor"]["lr"]), betas=tuple(o["reward_predictor"]["betas"]),
            weight_decay=float(o["reward_predictor"]["weight_decay"]))
        self.optimizers = (self.opt_generator, self.opt_critic, self.opt_reward_predictor)
        self.history = int(self.cfg["model"]["action_seq_len"]) - 1
        self.seq_len = self.gdm_loss.rollout_steps + self.history
        self.updates = 0
        self.eval()

    @property
    def networks(self) -> tuple:
        return self.generator, self.critic, self.reward_predictor

    def eval(self) -> None:
        for net in self.networks:
            net.eval()

    def make_env(self, action_spec, device="cpu") -> GATSWorldModelEnv:
        return world_model_env(self.generator, self.reward_predictor, action_spec, device=device)

    # ------------------------------------------------------------------ the step
    def sample(self, buffer, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` windows ``[B, seq_len]`` from ``buffer``, on the learner's device.
        Raises ``ValueError``/``RuntimeError`` when the buffer holds no valid window yet."""
        seqs = sample_sequences(buffer, int(self.cfg["batch_size"]), self.seq_len, generator=generator,
                                **self._recency())
        return seqs.to(self.device)

    def _recency(self) -> dict:
        """The ``sampler`` section as :class:`~gats_rl.data.RecencySampler` weights (none for ``uniform``)."""
        s = self.cfg["sampler"]
        if s["type"] != "recency":
            return {"half_life": None, "power": None, "uniform_mix": 0.0}
        return {"half_life": s["half_life"], "power": s["power"],
                "uniform_mix": float(s["uniform_mix"])}

    def sample_rp(self, buffer, generator: torch.Generator | None = None) -> TensorDictBase | None:
        """The RP's own transitions when ``rp_class_shares`` is set (as many as
        :meth:`rp_batch` takes from the windows, drawn by reward class with the GDM's
        recency weights within a class), else None (the RP trains on the windows)."""
        if self.rp_class_shares is None:
            return None
        per_window = self.gdm_loss.rollout_steps if self.cfg["rp_transitions"] == "all" else 1
        correct = self.cfg["rp_prior_correction"]
        batch = sample_reward_classes(buffer, int(self.cfg["batch_size"]) * per_window, self.rp_class_shares,
                                      generator=generator, **self._recency(),
                                      adjustment_key=self.rp_loss.tensor_keys.logit_adjustment if correct else None)
        return batch.to(self.device)

    def rp_batch(self, seqs: TensorDictBase) -> TensorDictBase:
        """The transitions of the windows the RP trains on (``rp_transitions``: all, or the first of each)."""
        tr = seqs[:, self.history:]
        if self.cfg["rp_transitions"] == "first":
            tr = tr[:, :1]
        return tr.reshape(-1)

    @staticmethod
    def finite(out: TensorDictBase, rp_out: TensorDictBase) -> str | None:
        """The default check: why the losses are unusable (not finite), or None."""
        for key in ("loss_generator", "loss_critic", "wasserstein"):
            if not torch.isfinite(out[key]).all():
                return f"{key} is {float(out[key].detach())}"
        if not torch.isfinite(rp_out["loss_reward"]):
            return f"loss_reward is {float(rp_out['loss_reward'])}"
        return None

    def step(self, seqs: TensorDictBase, *, rp_transitions: TensorDictBase | None = None,
             check: Callable | None = None,
             hook: Callable[[TensorDictBase], None] | None = None) -> tuple[TensorDictBase, TensorDictBase, str | None]:
        """One GDM + RP update on the windows ``seqs`` (the RP on ``rp_transitions`` when
        given, e.g. from :meth:`sample_rp`, else on :meth:`rp_batch` of the windows);
        returns ``(gdm_out, rp_out, veto)``.

        ``check(gdm_out, rp_out)`` returns a reason to skip the step or None (default:
        :meth:`finite`); ``hook(gdm_out)`` sees the losses before the check (tests use it
        to inject a divergence). Nothing is stepped when ``veto`` is not None."""
        for net in self.networks:
            net.train()
        try:
            with autocast_context(self.autocast, self.device):
                out = self.gdm_loss(gdm_batch_from_sequences(seqs, history=self.history))
                rp_out = self.rp_loss(rp_transitions if rp_transitions is not None else self.rp_batch(seqs))
            if hook is not None:
                hook(out)
            reason = (check or self.finite)(out, rp_out)
            if reason is not None:
                return out.detach(), rp_out.detach(), reason
            for opt in self.optimizers:
                opt.zero_grad(set_to_none=True)
            # Both GDM terms in one backward: GDMLoss routes each one to its own network.
            (out["loss_generator"] + out["loss_critic"] + rp_out["loss_reward"]).backward()
            for opt in self.optimizers:
                opt.step()
        finally:
            self.eval()
        self.updates += 1
        return out.detach(), rp_out.detach(), None

    def update(self, buffer) -> dict | None:
        """:meth:`sample` + :meth:`step` on a live replay buffer; returns the step's
        metrics, or None (nothing stepped) when the buffer has no valid window yet or the
        losses are not finite."""
        try:
            seqs = self.sample(buffer)
            rp_transitions = self.sample_rp(buffer)
        except (RuntimeError, ValueError):
            return None  # not enough consecutive frames yet
        out, rp_out, reason = self.step(seqs, rp_transitions=rp_transitions)
        if reason is not None:
            return None
        return {"gdm/l2": float(out["l2"]), "gdm/wasserstein": float(out["wasserstein"]),
                "gdm/loss_reward": float(rp_out["loss_reward"]), "gdm/rp_accuracy": float(rp_out["accuracy"])}

    # ------------------------------------------------------------------ state
    def modules(self) -> dict:
        """Each network and optimiser by its checkpoint key."""
        return {name: getattr(self, name) for name in self.STATE_KEYS}

    def state_dict(self) -> dict:
        return {name: m.state_dict() for name, m in self.modules().items()} | {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        state = {self.LEGACY_KEYS.get(k, k): v for k, v in state.items()}
        for name, m in self.modules().items():
            m.load_state_dict(state[name])
        self.updates = int(state.get("updates", 0))
        self.eval()
