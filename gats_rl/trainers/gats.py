"""GATS (Algorithm 1 of the paper) on TorchRL: DQN whose actions come from a tree search.

The loop is :class:`~gats_rl.trainers.dqn.DQNTrainer`'s (a TorchRL ``Collector``,
replay buffer, ``DQNLoss``, target updater); what changes is the policy, a
``TensorDictSequential`` of stages that talk through tensordict keys:

    TreeSearchPolicy (writes "action", "plan_value", and "search_tree" for Dyna)
    -> DynaQStage        (dyna.enabled: reads "search_tree", stores generated transitions, drops the tree)
    -> OptimisticAction  (optimism.enabled: reads "plan_value", writes "action" = argmax Xi + C)
    -> EGreedyModule     (DQNTrainer's; its epsilon is 0 under optimism)

The model env is the exact model for Goldfish (``planner.model: exact``; the paper's
study gives GATS the true model) or, for Atari (``planner.model: gdm``), the GDM + RP
world model, learned online by :class:`~gats_rl.world_model.WorldModelLearner` (the
update step of ``gats-rl gdm train``): every ``world_model.update_every`` decision
steps, one step on recency-weighted windows of the same replay buffer. Options:
``q_prime`` (leaves bootstrapped by Q', fit on generated frames), ``optimism``
(Wasserstein bonus network ``C``, learned like Q by :class:`~gats_rl.value.DQNLearner`),
``planner.start_frames`` (act on Q alone during a warm-up, as the authors' code does).
Every update batch mixes real and generated transitions in the ratio
``dyna.generated_fraction`` when Dyna-Q is on.
"""

from __future__ import annotations

import warnings

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from gats_rl.checkpoint import atomic_replace_dir, load_checkpoint, recover_dir
from gats_rl.data.replay import make_replay_buffer
from gats_rl.envs import GoldfishEnv, TrueModelEnv
from gats_rl.planners import TreeSearchPolicy
from gats_rl.planners.dyna import DynaQStage, make_dyna_strategy, transition_keys
from gats_rl.planners.search import num_actions_of
from gats_rl.trainers.dqn import DQNTrainer
from gats_rl.value import DQNLearner, QPrimeLearner, make_q_network

__all__ = ["GATSTrainer", "PlanningSwitch", "make_model_env", "make_dyna_stage", "train_gats"]


def make_model_env(cfg: dict, env) -> TrueModelEnv:
    """The exact model env the planner searches on (``planner.model: exact``)."""
    kind = cfg["planner"].get("model", "exact")
    if kind != "exact":
        raise ValueError(f"planner.model must be 'exact' or 'gdm', got {kind!r}")
    base = getattr(env, "base_env", env)
    if isinstance(base, GoldfishEnv):
        return TrueModelEnv.from_goldfish(base, device=cfg.get("device", "cpu"))
    raise ValueError(
        f"planner.model='exact' needs an env with a known model (goldfish); env.name is {cfg['env']['name']!r}. "
        f"For Atari use planner.model='gdm', the learned GDM + RP world model (preset gats_pong)."
    )


def make_dyna_stage(dcfg: dict, planner: TreeSearchPolicy, sink) -> DynaQStage:
    """The ``dyna`` section's strategy as a stage after ``planner`` (built with ``return_tree=True``)."""
    keys = transition_keys(planner.state_keys)
    name = dcfg.get("strategy", "leaves")
    kwargs = {"keys": keys}
    if name in ("leaves", "random", "geometric"):
        kwargs["num"] = int(dcfg.get("num", 4))
    if name == "geometric":
        kwargs["p"] = float(dcfg.get("p", 0.5))
    if name == "eps_greedy_path":
        kwargs["eps"] = float(dcfg.get("eps", 0.1))
    return DynaQStage(make_dyna_strategy(name, **kwargs), sink, value_module=planner.value_module, keys=keys,
                      tree_key=planner.tensor_keys.tree)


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

    Config sections on top of the DQN ones (presets ``gats_goldfish``, ``gats_pong``):
    ``planner`` (``depth``, ``model``, ``start_frames``, ``transposition_key``,
    ``chunk_size``, ``max_tree_bytes``, ``model_dtype``), ``dyna`` (``enabled``,
    ``strategy``, ``num``, ``eps``, ``p``, ``buffer_size``, ``generated_fraction``), and
    for ``model: gdm`` the ``world_model`` (the GDM preset's section plus
    ``update_every``, ``learning_starts``), ``q_prime`` and ``optimism`` sections.
    """

    #: Settings added after the first checkpoints were written, and what their absence means.
    added_settings = {"world_model.autocast": None, "world_model.model.generator_final_skip": False,
                      "world_model.rp_transitions": "all"}

    policy_output_keys = DQNTrainer.policy_output_keys + ("plan_value", "chosen_plan_value", "optimistic_value")

    def _make_actor(self):
        pcfg = self.cfg["planner"]
        self.world_model = None
        if pcfg.get("model", "exact") == "gdm":
            from gats_rl.world_model import WorldModelLearner

            wcfg = self.cfg.get("world_model")
            if not wcfg:
                raise ValueError("planner.model='gdm' needs a 'world_model' config section (see preset gats_pong)")
            self.world_model = WorldModelLearner(wcfg, num_actions_of(self.env.action_spec), device=self.device)
            self.model_env = self.world_model.make_env(self.env.action_spec, device=self.device)
        else:
            self.model_env = make_model_env(self.cfg, self.env)
        # Q' (paper appendix "Q function on generated frames"): a second Q network, fit
        # to the DQN's values on generated frames, bootstraps the leaves (which are generated).
        self.q_prime = None
        leaf_value = self.q
        qcfg = self.cfg.get("q_prime") or {}
        if qcfg.get("enabled", False):
            if self.world_model is None:
                raise ValueError("q_prime.enabled needs planner.model='gdm': Q' learns on generated frames")
            self.q_prime = QPrimeLearner(make_q_network(self.cfg, self.env).to(self.device), self.q,
                                         self.world_model.generator, lr=float(qcfg.get("lr", 1e-4)),
                                         betas=tuple(qcfg.get("betas", (0.5, 0.999))))
            leaf_value = self.q_prime.network
        dcfg = self.cfg.get("dyna") or {}
        use_dyna = bool(dcfg.get("enabled", False)) and int(pcfg["depth"]) > 0
        self.planner = TreeSearchPolicy(
            self.model_env, leaf_value, depth=int(pcfg["depth"]), gamma=float(self.cfg["loss"]["gamma"]),
            transposition_key=pcfg.get("transposition_key"), chunk_size=pcfg.get("chunk_size"),
            max_tree_bytes=int(pcfg.get("max_tree_bytes", 2**30)), return_tree=use_dyna,
            model_dtype=getattr(torch, pcfg["model_dtype"]) if pcfg.get("model_dtype") else None,
        )
        stages = [self.planner]
        self.dyna = None
        if use_dyna:
            self.generated = make_replay_buffer(int(dcfg.get("buffer_size", 100_000)),
                                                int(self.cfg["buffer"]["batch_size"]))
            self.dyna = make_dyna_stage(dcfg, self.planner, self.generated)
            stages.append(self.dyna)
        self.bonus = None
        ocfg = self.cfg.get("optimism") or {}
        if ocfg.get("enabled", False):
            stages.append(self._make_optimism(ocfg))
        actor = TensorDictSequential(*stages) if len(stages) > 1 else self.planner
        # Evaluation acts greedily on Xi: no optimism bonus, and the Dyna stage (recording
        # off during evaluate) only drops the tree.
        self.eval_actor = TensorDictSequential(self.planner, self.dyna) if self.dyna is not None else self.planner
        start = int(pcfg.get("start_frames", 0) or 0)
        if start > 0:
            # The authors' code plans only after a warm-up: act greedily on Q before that.
            actor = PlanningSwitch(self.q, actor, lambda: self.counters["frames"] >= start)
        return actor

    def _make_optimism(self, ocfg):
        """Wasserstein optimism (paper section 4): a bonus network C trained like Q on the
        critic-gap bonus, and actions by argmax Xi + C instead of epsilon-greedy."""
        if self.world_model is None:
            raise ValueError("optimism.enabled needs planner.model='gdm': the bonus comes from the GDM critic")
        from gats_rl.models import make_gdm_critic_module, make_gdm_generator_module
        from gats_rl.planners.optimism import OptimisticAction, WassersteinBonus

        n = self.planner.num_actions
        self.bonus = WassersteinBonus(
            make_gdm_generator_module(n, generator=self.world_model.generator),
            make_gdm_critic_module(n, critic=self.world_model.critic),
            c=float(ocfg.get("c", 1.0)), w_scale=float(ocfg.get("w_scale", 1.0)))
        self.c_net = make_q_network(self.cfg, self.env).to(self.device)
        # "the same way we learn Q": DQNLoss on the bonus reward (plain DQN, no clipping).
        self.c_learner = DQNLearner(self.c_net, self.env.action_spec, self.cfg, double_dqn=False, max_grad_norm=None)
        # The paper explores by optimism, not epsilon-greedy.
        for name in ("eps", "eps_init", "eps_end"):
            getattr(self.greedy, name).zero_()
        return OptimisticAction.after(self.planner, self.c_net)

    def _after_update(self, batch) -> None:
        if self.bonus is None:
            return
        from gats_rl.planners.optimism import bonus_transitions

        with torch.no_grad():
            bonus = self.bonus(batch.select("pixels", "action", ("next", "pixels")).clone()).get("bonus")
        self.c_learner.update(bonus_transitions(batch, bonus))

    def _after_batch(self, data) -> None:
        if self.world_model is None:
            return
        wcfg = self.cfg["world_model"]
        frames = self.counters["frames"]
        fresh = frames - max(frames - data.numel(), int(wcfg.get("learning_starts", 0)))
        if fresh <= 0:
            return
        # GDM + RP every `update_every` decision steps (paper: 16, 4x less often than Q).
        self.counters["gdm_credit"] = self.counters.get("gdm_credit", 0.0) + fresh / float(wcfg["update_every"])
        k = int(self.counters["gdm_credit"])
        self.counters["gdm_credit"] -= k
        for _ in range(k):
            metrics = self.world_model.update(self.buffer)
            if metrics is not None:
                for name, value in metrics.items():
                    self._log(name, value, frames)
                if self.q_prime is not None:
                    self._log("q_prime/q_gap", self.q_prime.update(self.buffer.sample().to(self.device)), frames)
        self.counters["gdm_updates"] = self.world_model.updates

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
            state["q_prime"] = self.q_prime.state_dict()
        if self.bonus is not None:
            state["optimism"] = self.c_learner.state_dict()
        return state

    def save(self) -> None:
        if self.dyna is not None and self.cfg["checkpoint"].get("save_buffer", False):
            atomic_replace_dir(lambda d: self.generated.dumps(d), self.run_dir / "generated_buffer")
        super().save()

    def _load(self, path) -> None:
        super()._load(path)
        if self.world_model is not None:
            state = load_checkpoint(path)
            self.world_model.load_state_dict(state["world_model"])
            if self.q_prime is not None:
                self.q_prime.load_state_dict(state["q_prime"])
            if self.bonus is not None:
                self.c_learner.load_state_dict(state["optimism"])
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
