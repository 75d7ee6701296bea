"""Losses. DQN / Double DQN use TorchRL's ``DQNLoss`` directly (see ``gats_rl.trainers.dqn``);
the GDM, reward-predictor and Q' losses land here."""

from gats_rl.objectives.gdm import (
    GDMLoss,
    QPrimeLoss,
    RewardPredictorLoss,
    make_gdm_optimizers,
    make_q_prime_optimizer,
    make_reward_predictor_optimizer,
    reward_metrics,
)

__all__: list[str] = []

__all__ += [
    "GDMLoss",
    "QPrimeLoss",
    "RewardPredictorLoss",
    "make_gdm_optimizers",
    "make_q_prime_optimizer",
    "make_reward_predictor_optimizer",
    "reward_metrics",
]
