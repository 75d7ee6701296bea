"""Training loops: Algorithm 1 once (:mod:`loop`: GATS, and DQN / Double DQN as the same
loop without a planner), on the run lifecycle of :mod:`run`, and the world model offline
(:mod:`gdm`). The Goldfish study is :mod:`gats_rl.study`."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.trainers.gdm import GDMDivergenceError, GDMTrainer, train_gdm
from gats_rl.trainers.loop import DQNTrainer, GATSTrainer, build_parts, train
from gats_rl.trainers.run import RunFolder

__all__ = ["DQNTrainer", "GATSTrainer", "GDMDivergenceError", "GDMTrainer", "RunFolder", "build_parts", "train",
           "train_gdm"]
