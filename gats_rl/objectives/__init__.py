"""Losses. DQN / Double DQN use TorchRL's ``DQNLoss`` directly (see ``gats_rl.trainers.dqn``);
the GDM, reward-predictor and Q' losses land here."""

__all__: list[str] = []
