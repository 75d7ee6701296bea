"""gats_rl: Generative Adversarial Tree Search on TorchRL."""

__version__ = "0.1.0"
