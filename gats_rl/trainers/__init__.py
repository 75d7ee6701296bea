"""Training loops: DQN / Double DQN (:mod:`dqn`), GATS, Algorithm 1 (:mod:`gats`), the
world model offline (:mod:`gdm`) and the Goldfish study (:mod:`goldfish_study`)."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.trainers.dqn import DQNTrainer, train_dqn
from gats_rl.trainers.gats import GATSTrainer, train_gats
from gats_rl.trainers.gdm import GDMDivergenceError, GDMTrainer, train_gdm
from gats_rl.trainers.goldfish_study import run_study

__all__ = ["DQNTrainer", "GATSTrainer", "GDMDivergenceError", "GDMTrainer", "run_study", "train_dqn", "train_gats",
           "train_gdm"]
