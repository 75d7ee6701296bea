"""Networks: Q networks (:mod:`q_networks`), the GDM generator and critic
(:mod:`dynamics`) and the reward predictor (:mod:`reward`). (The Goldfish study's stacked
ensembles are :mod:`gats_rl.study.ensemble`.)"""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.models.dynamics import (
    GDMCritic,
    GDMGenerator,
    action_to_one_hot,
    frames_from_gdm,
    frames_to_gdm,
    gdm_rollout,
    make_gdm_critic_module,
    make_gdm_generator_module,
)
from gats_rl.models.q_networks import NatureCNN, make_mlp_q_network, make_nature_q_network, q_actor
from gats_rl.models.reward import (
    REWARD_CLASSES,
    RewardPredictor,
    class_to_reward,
    make_reward_predictor_module,
    reward_to_class,
)

__all__ = [
    "NatureCNN",
    "make_mlp_q_network",
    "make_nature_q_network",
    "q_actor",
    "GDMCritic",
    "GDMGenerator",
    "action_to_one_hot",
    "frames_from_gdm",
    "frames_to_gdm",
    "gdm_rollout",
    "make_gdm_critic_module",
    "make_gdm_generator_module",
    "REWARD_CLASSES",
    "RewardPredictor",
    "class_to_reward",
    "make_reward_predictor_module",
    "reward_to_class",
]
