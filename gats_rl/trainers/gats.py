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

from tensordict.nn import TensorDictSequential

from gats_rl.data.persist import load_buffer, save_buffer
from gats_rl.planners import PlanningSwitch
from gats_rl.trainers.builders import (
    POLICY_OUTPUT_KEYS,
    make_dyna,
    make_model_env,
    make_optimism,
    make_planner,
    make_q_prime,
    make_world_model,
    sample_batch,
    update_bonus_network,
    updates_earned,
)
from gats_rl.trainers.dqn import DQNTrainer

__all__ = ["GATSTrainer", "train_gats"]


class GATSTrainer(DQNTrainer):
    """DQN / Double DQN acting through the GATS planner (see the module docstring).

    Config sections on top of the DQN ones (presets ``gats_goldfish``, ``gats_pong``):
    ``planner`` (``depth``, ``model``, ``start_frames``, ``transposition_key``,
    ``chunk_size``, ``max_tree_bytes``, ``model_dtype``), ``dyna`` (``enabled``,
    ``strategy``, ``num``, ``eps``, ``p``, ``buffer_size``, ``generated_fraction``), and
    for ``model: gdm`` the ``world_model`` (the GDM preset's section plus
    ``update_every``, ``learning_starts``), ``q_prime`` and ``optimism`` sections. Its
    parts come from :mod:`gats_rl.trainers.builders`, as the example trainer's do.
    """

    #: Settings added after the first checkpoints were written, and what their absence means.
    added_settings = {"world_model.autocast": None, "world_model.model.generator_final_skip": False,
                      "world_model.model.generator_output": "frame", "world_model.loss.change_weight": 1.0,
                      "world_model.loss.change_threshold": 0.05, "world_model.loss.pixel_clip": None, "world_model.loss.change_mask": "target",
                      "world_model.loss.ghost_weight": None,
                      "planner.type": "full",
                      "planner.uct": {"num_simulations": 20, "max_depth": 10, "exploration": "puct", "c": None,
                                      "prior_temperature": 1.0, "backup": "max", "action_rule": "max_value"},
                      "world_model.rp_transitions": "all", "world_model.rp_class_shares": None,
                  "world_model.rp_prior_correction": False}

    policy_output_keys = POLICY_OUTPUT_KEYS

    def _make_actor(self):
        self.world_model = make_world_model(self.cfg, self.env)
        self.model_env = make_model_env(self.cfg, self.env, self.world_model)
        # Q' (paper appendix "Q function on generated frames"): a second Q network, fit
        # to the DQN's values on generated frames, bootstraps the leaves (which are generated).
        self.q_prime = make_q_prime(self.cfg, self.env, self.q, self.world_model)
        self.planner = make_planner(self.cfg, self.model_env, self.q_prime.network if self.q_prime else self.q)
        self.dyna, self.generated = make_dyna(self.cfg, self.planner)
        self.bonus, self.c_learner, optimistic = make_optimism(self.cfg, self.env, self.planner, self.world_model)
        if self.bonus is not None:
            self.c_net = optimistic.bonus_module  # the network C the learner trains
            # The paper explores by optimism, not epsilon-greedy.
            for name in ("eps", "eps_init", "eps_end"):
                getattr(self.greedy, name).zero_()
        stages = [s for s in (self.planner, self.dyna, optimistic) if s is not None]
        actor = TensorDictSequential(*stages) if len(stages) > 1 else self.planner
        # Evaluation acts greedily on Xi: no optimism bonus, and the Dyna stage (recording
        # off during evaluate) only drops the tree.
        self.eval_actor = TensorDictSequential(self.planner, self.dyna) if self.dyna is not None else self.planner
        from gats_rl.trainers.builders import collector_backend

        backend, _ = collector_backend(self.cfg)
        if self.dyna is not None and backend != "direct":
            raise ValueError(
                f"dyna.enabled with collector.backend {backend!r} is not supported yet: the workers' planners "
                "would pick the generated transitions in their own processes, away from the learner's Dyna "
                "buffer. Use collector.backend=direct for GATS + Dyna-Q.")
        self.switch = None
        self.start_frames = int(self.cfg["planner"].get("start_frames", 0) or 0)
        if self.start_frames > 0:
            # A buffer, not a callable on this trainer: it reaches remote workers with the weights.
            actor = self.switch = PlanningSwitch(self.q, actor)
        return actor

    def _before_collect(self) -> None:
        self._update_switch()

    def _update_switch(self) -> None:
        if self.switch is not None:
            self.switch.set_active(self.counters["frames"] >= self.start_frames)

    def _after_update(self, batch) -> None:
        if self.bonus is not None:
            update_bonus_network(self.bonus, self.c_learner, batch)

    def _after_batch(self, data) -> None:
        self._update_switch()
        if self.world_model is None:
            return
        wcfg = self.cfg["world_model"]
        frames = self.counters["frames"]
        # GDM + RP every `update_every` decision steps (paper: 16, 4x less often than Q).
        k, self.counters["gdm_credit"] = updates_earned(self.counters.get("gdm_credit", 0.0), frames, data.numel(),
                                                        float(wcfg["update_every"]), int(wcfg.get("learning_starts", 0)))
        for _ in range(k):
            metrics = self.world_model.update(self.buffer)
            if metrics is not None:
                for name, value in metrics.items():
                    self._log(name, value, frames)
                if self.q_prime is not None:
                    self._log("q_prime/q_gap", self.q_prime.update(self.buffer.sample().to(self.device)), frames)
        self.counters["gdm_updates"] = self.world_model.updates

    def _sample_batch(self):
        return sample_batch(self.cfg, self.buffer, self.dyna, self.generated).to(self.device)

    def state_dict(self) -> dict:
        state = super().state_dict()
        if self.world_model is not None:
            state["world_model"] = self.world_model.state_dict()
        if self.q_prime is not None:
            state["q_prime"] = self.q_prime.state_dict()
        if self.bonus is not None:
            state["optimism"] = self.c_learner.state_dict()
        return state

    def _state_folders(self) -> dict:
        folders = super()._state_folders()
        if self.dyna is not None and self.cfg["checkpoint"].get("save_buffer", False):
            folders["generated_buffer"] = lambda d: save_buffer(self.generated, d)
        return folders

    def _load_state(self, state: dict) -> None:
        if self.world_model is not None:
            self.world_model.load_state_dict(state["world_model"])
            if self.q_prime is not None:
                self.q_prime.load_state_dict(state["q_prime"])
            if self.bonus is not None:
                self.c_learner.load_state_dict(state["optimism"])
        gen_dir = self._state_folder(state, "generated_buffer")
        if self.dyna is not None and self.cfg["checkpoint"].get("save_buffer", False) and gen_dir is not None:
            load_buffer(self.generated, gen_dir, "the run's saved Dyna-Q buffer")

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
