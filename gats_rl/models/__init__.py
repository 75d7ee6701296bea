"""Networks: Q networks now; the GDM generator, critic and reward predictor later."""

from gats_rl.models.gdm import (
    REWARD_CLASSES,
    GDMCritic,
    GDMGenerator,
    RewardPredictor,
    action_to_one_hot,
    class_to_reward,
    frames_from_gdm,
    frames_to_gdm,
    gdm_rollout,
    make_gdm_critic_module,
    make_gdm_generator_module,
    make_reward_predictor_module,
    reward_to_class,
)
from gats_rl.models.q_networks import NatureCNN, make_mlp_q_network, make_nature_q_network, q_actor

__all__ = ["NatureCNN", "make_mlp_q_network", "make_nature_q_network", "q_actor"]
__all__ += [
    "REWARD_CLASSES",
    "GDMCritic",
    "GDMGenerator",
    "RewardPredictor",
    "action_to_one_hot",
    "class_to_reward",
    "frames_from_gdm",
    "frames_to_gdm",
    "gdm_rollout",
    "make_gdm_critic_module",
    "make_gdm_generator_module",
    "make_reward_predictor_module",
    "reward_to_class",
]
