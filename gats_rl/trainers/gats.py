"""GATS (Algorithm 1 of the paper) on TorchRL: DQN whose actions come from a tree search.

The loop is :class:`~gats_rl.trainers.dqn.DQNTrainer`'s (a TorchRL ``Collector``,
replay buffer, ``DQNLoss``, target updater); what changes:

* the collector's policy is ``TreeSearchPolicy(model_env, Q)`` followed by
  ``EGreedyModule``, so every real action is the argmax of the planner's ``Xi``;
* with ``dyna.enabled``, a Dyna-Q strategy picks transitions from each search tree
  into a second replay buffer, and every update batch mixes real and generated
  transitions in the ratio ``dyna.generated_fraction``.

The model env is the exact model for Goldfish (``planner.model: exact``; the paper's
study gives GATS the true model) or, for Atari (``planner.model: gdm``), the GDM + RP
world model, learned online: every ``gdm.update_every`` decision steps one GDM + RP
step on recency-weighted sequences from the same replay buffer. Options: ``q_prime``
(leaves bootstrapped by Q', fit on generated frames), ``optimism`` (Wasserstein bonus
network, actions by ``argmax Xi + C`` instead of epsilon-greedy), ``planner.start_frames``
(act on Q alone during a warm-up, as the authors' code does).
"""

from __future__ import annotations

import warnings

import torch
from tensordict.nn import TensorDictModuleBase

from gats_rl.envs import GoldfishEnv, TrueModelEnv
from gats_rl.planners import TreeSearchPolicy
from gats_rl.planners.dyna import make_dyna_strategy, transition_keys
from gats_rl.trainers.checkpoint import atomic_replace_dir, recover_dir
from gats_rl.trainers.dqn import DQNTrainer
from gats_rl.trainers.replay import make_replay_buffer

__all__ = ["GATSTrainer", "DynaRecorder", "make_model_env", "train_gats"]


def make_model_env(cfg: dict, env) -> TrueModelEnv:
    """The env the planner searches on, for ``cfg["planner"]["model"]``."""
    kind = cfg["planner"].get("model", "exact")
    base = getattr(env, "base_env", env)
    if kind == "exact":
        if isinstance(base, GoldfishEnv):
            return TrueModelEnv.from_goldfish(base, device=cfg.get("device", "cpu"))
        raise ValueError(
            f"planner.model='exact' needs an env with a known model (goldfish); env.name is {cfg['env']['name']!r}. "
            f"Atari planning uses the learned GDM world model, which lands with the GDM issue."
        )
    raise ValueError(f"planner.model must be 'exact' for now, got {kind!r}")


class DynaRecorder(TensorDictModuleBase):
    """Runs a :class:`TreeSearchPolicy` and keeps the Dyna-Q ``strategy``'s picks from
    each search tree in ``self.pending`` (a list of transition tensordicts).

    Reads and writes what the planner does. ``recording = False`` turns the
    bookkeeping off (evaluation)."""

    def __init__(self, planner: TreeSearchPolicy, strategy, keys):
        super().__init__()
        planner.return_tree = True
        self.planner, self.strategy, self.keys = planner, strategy, list(keys)
        self.in_keys, self.out_keys = planner.in_keys, planner.out_keys
        self.pending = []
        self.recording = True

    def forward(self, tensordict):
        out = self.planner(tensordict)
        if self.recording and self.planner.last_tree:
            picked = self.strategy(self.planner.last_tree, self.planner.value_module)
            if picked is not None and picked.numel():
                self.pending.append(picked.select(*self.keys).clone())
        self.planner.last_tree = None
        return out


class PlanningSwitch(TensorDictModuleBase):
    """Acts with ``q`` until ``ready()`` is true, then with ``planner`` (same keys)."""

    def __init__(self, q, planner, ready):
        super().__init__()
        self.q, self.planner, self.ready = q, planner, ready
        self.in_keys, self.out_keys = planner.in_keys, planner.out_keys

    def forward(self, tensordict):
        return self.planner(tensordict) if self.ready() else self.q(tensordict)


class GATSTrainer(DQNTrainer):
    """DQN / Double DQN acting through the GATS planner (see the module docstring).

    Config sections on top of the DQN ones (``examples/configs/gats_goldfish.yaml``,
    ``gats_pong.yaml``): ``planner`` (``depth``, ``model``, ``start_frames``,
    ``transposition_key``, ``chunk_size``, ``max_tree_bytes``, ``model_dtype``), ``dyna``
    (``enabled``, ``strategy``, ``num``, ``eps``, ``p``, ``buffer_size``,
    ``generated_fraction``), and for ``model: gdm`` the ``gdm``, ``q_prime`` and
    ``optimism`` sections.
    """

    #: Settings added after the first checkpoints were written, and what their absence means.
    added_settings = {"gdm.autocast": None, "gdm.model.generator_final_skip": False}

    policy_output_keys = DQNTrainer.policy_output_keys + ("plan_value", "chosen_plan_value")

    def _make_actor(self):
        pcfg = self.cfg["planner"]
        self.world_model = None
        if pcfg.get("model", "exact") == "gdm":
            from gats_rl.planners.tree import num_actions_of
            from gats_rl.trainers.gdm import WorldModelLearner

            gcfg = self.cfg.get("gdm")
            if not gcfg:
                raise ValueError("planner.model='gdm' needs a 'gdm' config section (see examples/configs/gats_pong.yaml)")
            self.world_model = WorldModelLearner(gcfg, num_actions_of(self.env.action_spec), device=self.device)
            self.model_env = self.world_model.make_env(self.env.action_spec, device=self.device)
        else:
            self.model_env = make_model_env(self.cfg, self.env)
        # Q' (paper appendix "Q function on generated frames"): a second Q network, fit
        # to the DQN's values on generated frames, bootstraps the leaves (which are generated).
        self.q_prime = None
        leaf_value = self.q
        if (self.cfg.get("q_prime") or {}).get("enabled", False):
            if self.world_model is None:
                raise ValueError("q_prime.enabled needs planner.model='gdm': Q' learns on generated frames")
            from gats_rl.objectives.gdm import QPrimeLoss, make_q_prime_optimizer
            from gats_rl.trainers.dqn import make_q_network

            self.q_prime = make_q_network(self.cfg, self.env).to(self.device)
            self.q_prime.load_state_dict(self.q.state_dict())  # start from the DQN's weights
            self.q_prime_loss = QPrimeLoss(self.q_prime, self.q)
            qcfg = self.cfg["q_prime"]
            self.q_prime_opt = make_q_prime_optimizer(self.q_prime, lr=float(qcfg.get("lr", 1e-4)),
                                                      betas=tuple(qcfg.get("betas", (0.5, 0.999))))
            leaf_value = self.q_prime
        self.planner = TreeSearchPolicy(
            self.model_env, leaf_value, depth=int(pcfg["depth"]), gamma=float(self.cfg["loss"]["gamma"]),
            transposition_key=pcfg.get("transposition_key"), chunk_size=pcfg.get("chunk_size"),
            max_tree_bytes=int(pcfg.get("max_tree_bytes", 2**30)),
            model_dtype=getattr(torch, pcfg["model_dtype"]) if pcfg.get("model_dtype") else None,
        )
        self.eval_actor = self.planner
        dcfg = self.cfg.get("dyna") or {}
        self.dyna = None
        if dcfg.get("enabled", False) and self.planner.depth > 0:
            keys = transition_keys(self.planner.state_keys)
            name = dcfg.get("strategy", "leaves")
            kwargs = {"keys": keys}
            if name in ("leaves", "random", "geometric"):
                kwargs["num"] = int(dcfg.get("num", 4))
            if name == "geometric":
                kwargs["p"] = float(dcfg.get("p", 0.5))
            if name == "eps_greedy_path":
                kwargs["eps"] = float(dcfg.get("eps", 0.1))
            self.dyna = DynaRecorder(self.planner, make_dyna_strategy(name, **kwargs), keys)
            self.generated = make_replay_buffer(int(dcfg.get("buffer_size", 100_000)), int(self.cfg["buffer"]["batch_size"]))
            actor = self.dyna
        else:
            actor = self.planner
        self.bonus = None
        ocfg = self.cfg.get("optimism") or {}
        if ocfg.get("enabled", False):
            actor = self._make_optimism(ocfg, actor)
        start = int(pcfg.get("start_frames", 0) or 0)
        if start > 0:
            # The authors' code plans only after a warm-up: act greedily on Q before that.
            actor = PlanningSwitch(self.q, actor, lambda: self.counters["frames"] >= start)
        return actor

    def _make_optimism(self, ocfg, inner):
        """Wasserstein optimism (paper section 4): a bonus network C trained like Q on the
        critic-gap bonus, and actions by argmax Xi + C instead of epsilon-greedy."""
        if self.world_model is None:
            raise ValueError("optimism.enabled needs planner.model='gdm': the bonus comes from the GDM critic")
        from torchrl.objectives import DQNLoss, HardUpdate

        from gats_rl.models.gdm import make_gdm_critic_module, make_gdm_generator_module
        from gats_rl.planners.optimism import OptimisticPlanner, WassersteinBonus
        from gats_rl.trainers.dqn import make_optimizer, make_q_network

        n = self.planner.num_actions
        self.bonus = WassersteinBonus(
            make_gdm_generator_module(n, generator=self.world_model.generator),
            make_gdm_critic_module(n, critic=self.world_model.critic),
            c=float(ocfg.get("c", 1.0)), w_scale=float(ocfg.get("w_scale", 1.0)))
        self.c_net = make_q_network(self.cfg, self.env).to(self.device)
        self.c_loss = DQNLoss(self.c_net, loss_function=self.cfg["loss"].get("loss_function", "smooth_l1"),
                              delay_value=True, action_space=self.env.action_spec)
        self.c_loss.make_value_estimator(gamma=float(self.cfg["loss"]["gamma"]))
        self.c_target = HardUpdate(self.c_loss, value_network_update_interval=int(
            self.cfg["updates"]["target_update_interval"]))
        self.c_optim = make_optimizer(self.cfg, self.c_loss.parameters())
        # The paper explores by optimism, not epsilon-greedy.
        for name in ("eps", "eps_init", "eps_end"):
            getattr(self.greedy, name).zero_()
        return OptimisticPlanner(self.planner, self.c_net, inner=inner)

    def _after_update(self, batch) -> None:
        if self.bonus is None:
            return
        from gats_rl.planners.optimism import bonus_transitions

        with torch.no_grad():
            bonus = self.bonus(batch.select("pixels", "action", ("next", "pixels")).clone()).get("bonus")
        loss = self.c_loss(bonus_transitions(batch, bonus))["loss"]
        self.c_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.c_optim.step()
        self.c_target.step()

    def _after_batch(self, data) -> None:
        self._store_generated()
        if self.world_model is None:
            return
        gcfg = self.cfg["gdm"]
        frames = self.counters["frames"]
        fresh = frames - max(frames - data.numel(), int(gcfg.get("learning_starts", 0)))
        if fresh <= 0:
            return
        # GDM + RP every `update_every` decision steps (paper: 16, 4x less often than Q).
        self.counters["gdm_credit"] = self.counters.get("gdm_credit", 0.0) + fresh / float(gcfg["update_every"])
        k = int(self.counters["gdm_credit"])
        self.counters["gdm_credit"] -= k
        for _ in range(k):
            metrics = self.world_model.update(self.buffer)
            if metrics is not None:
                for name, value in metrics.items():
                    self._log(name, value, frames)
                if self.q_prime is not None:
                    self._log("q_prime/q_gap", self._update_q_prime(), frames)
        self.counters["gdm_updates"] = self.world_model.updates

    def _update_q_prime(self) -> float:
        """One Q' step: real next stacks vs the same stacks with the newest frame generated."""
        from gats_rl.envs.world_model import frames_to_uint8

        batch = self.buffer.sample().to(self.device)
        with torch.no_grad():
            gen = self.world_model.generator(batch["pixels"], batch["action"])
            stack = torch.cat([batch["pixels"][:, 1:], frames_to_uint8(gen).unsqueeze(1)], 1)
        from tensordict import TensorDict

        out = self.q_prime_loss(TensorDict({"pixels": batch["next", "pixels"], "generated_pixels": stack},
                                           batch.batch_size))
        self.q_prime_opt.zero_grad(set_to_none=True)
        out["loss_q_prime"].backward()
        self.q_prime_opt.step()
        return float(out["q_gap"])

    def _store_generated(self) -> None:
        if self.dyna is None or not self.dyna.pending:
            return
        self.generated.extend(torch.cat(self.dyna.pending, 0))
        self.dyna.pending.clear()

    def _sample_batch(self):
        if self.dyna is None or len(self.generated) == 0:
            return super()._sample_batch()
        bs = int(self.cfg["buffer"]["batch_size"])
        n_gen = int(round(float(self.cfg["dyna"].get("generated_fraction", 0.5)) * bs))
        keys = self.dyna.keys
        with warnings.catch_warnings():
            # Sampling fewer than the buffers' default batch is intended here.
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            real = self.buffer.sample(bs - n_gen).select(*keys)
            gen = self.generated.sample(n_gen).select(*keys)
        return torch.cat([real, gen], 0).to(self.device)

    def state_dict(self) -> dict:
        state = super().state_dict()
        if self.world_model is not None:
            state["world_model"] = self.world_model.state_dict()
        if self.q_prime is not None:
            state["q_prime"] = {"net": self.q_prime.state_dict(), "optim": self.q_prime_opt.state_dict()}
        if self.bonus is not None:
            state["optimism"] = {"loss": self.c_loss.state_dict(), "optim": self.c_optim.state_dict(),
                                 "target_counter": getattr(self.c_target, "counter", 0)}
        return state

    def save(self) -> None:
        if self.dyna is not None and self.cfg["checkpoint"].get("save_buffer", False):
            atomic_replace_dir(lambda d: self.generated.dumps(d), self.run_dir / "generated_buffer")
        super().save()

    def _load(self, path) -> None:
        super()._load(path)
        if self.world_model is not None:
            from gats_rl.trainers.checkpoint import load_checkpoint

            state = load_checkpoint(path)
            self.world_model.load_state_dict(state["world_model"])
            if self.q_prime is not None:
                self.q_prime.load_state_dict(state["q_prime"]["net"])
                self.q_prime_opt.load_state_dict(state["q_prime"]["optim"])
            if self.bonus is not None:
                self.c_loss.load_state_dict(state["optimism"]["loss"])
                self.c_optim.load_state_dict(state["optimism"]["optim"])
                self.c_target.counter = state["optimism"]["target_counter"]
        gen_dir = recover_dir(self.run_dir / "generated_buffer")
        if self.dyna is not None and self.cfg["checkpoint"].get("save_buffer", False) and gen_dir.exists():
            self.generated.loads(gen_dir)

    def evaluate(self) -> float:
        if self.dyna is not None:
            self.dyna.recording = False
        try:
            return super().evaluate()
        finally:
            if self.dyna is not None:
                self.dyna.recording = True

    def summary(self) -> dict:
        out = super().summary()
        out["planner_depth"] = self.planner.depth
        if self.dyna is not None:
            out["generated_buffer_size"] = len(self.generated)
        return out


def train_gats(cfg: dict, run_dir, *, resume: bool = False, **kwargs) -> dict:
    return GATSTrainer(cfg, run_dir, resume=resume, **kwargs).train()
