"""Value learning: DQN / Double DQN on TorchRL's ``DQNLoss`` (:mod:`dqn`, used for Q and
for the optimism bonus network) and Q' on generated frames (:mod:`q_prime`). (The
batched DQN of the Goldfish study's ensembles is :mod:`gats_rl.study.ensemble_dqn`.)"""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.value.dqn import DQNLearner, load_dqn_policy, make_optimizer, make_q_network
from gats_rl.value.q_prime import QPrimeLearner

__all__ = ["DQNLearner", "QPrimeLearner", "load_dqn_policy", "make_optimizer", "make_q_network"]
