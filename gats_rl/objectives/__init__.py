"""Losses written here, as TorchRL ``LossModule``s: the GDM's (:mod:`dynamics`), the
reward predictor's (:mod:`reward`) and Q''s (:mod:`q_prime`). DQN / Double DQN use
TorchRL's own ``DQNLoss`` (see :mod:`gats_rl.value`)."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.objectives.dynamics import GDMLoss, make_gdm_optimizers
from gats_rl.objectives.q_prime import QPrimeLoss, make_q_prime_optimizer
from gats_rl.objectives.reward import (
    RewardPredictorLoss,
    make_reward_predictor_optimizer,
    reward_metrics,
)

__all__ = [
    "GDMLoss",
    "QPrimeLoss",
    "RewardPredictorLoss",
    "make_gdm_optimizers",
    "make_q_prime_optimizer",
    "make_reward_predictor_optimizer",
    "reward_metrics",
]
