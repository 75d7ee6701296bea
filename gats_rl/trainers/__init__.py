"""Training loops: DQN / Double DQN now; GDM + RP and the GATS loop later."""

from gats_rl.trainers.dqn import DQNTrainer, make_env, make_q_network, train_dqn
from gats_rl.trainers.samplers import RecencySampler, gdm_batch_from_sequences, sample_sequences

__all__ = ["DQNTrainer", "make_env", "make_q_network", "train_dqn"]
__all__ += ["RecencySampler", "gdm_batch_from_sequences", "sample_sequences"]
