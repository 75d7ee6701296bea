"""What the GATS example needs beyond the library's builders
(:mod:`gats_rl.trainers.builders`, shared with ``gats-rl gats``, one per part of
Algorithm 1): the config switch and greedy evaluation of the planner. GATS is DQN
acting through a planner, so the DQN example's helpers (logger, episode logging) serve
here too: they are imported from ``examples/dqn/utils.py``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from tensordict.nn import TensorDictSequential

from gats_rl.config import load_config
from gats_rl.planners import TreeSearchPolicy
from gats_rl.trainers.builders import evaluate_policy

HERE = Path(__file__).resolve().parent

# The DQN example's utils.py, under a name of its own (both files are called utils.py).
_spec = importlib.util.spec_from_file_location("dqn_example_utils", HERE.parent / "dqn" / "utils.py")
dqn_utils = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(dqn_utils)
log_episodes, log_means, make_logger = dqn_utils.log_episodes, dqn_utils.log_means, dqn_utils.make_logger


def load_example_config(argv: list[str]) -> dict:
    """``config.yaml`` (Goldfish, exact model), or ``config_gdm.yaml`` (Pong, learned GDM) when ``planner.model=gdm`` is given."""
    model = dqn_utils.override_value(argv, "planner.model")
    return load_config(HERE / ("config_gdm.yaml" if model == "gdm" else "config.yaml"), argv)


def evaluate_planner(cfg: dict, planner: TreeSearchPolicy, dyna=None, *, seed: int) -> float:
    """:func:`~gats_rl.trainers.builders.evaluate_policy` of the planner alone: greedy on Xi,
    without the optimism bonus; the Dyna-Q stage only drops the trees."""
    if dyna is None:
        return evaluate_policy(cfg, planner, seed)
    dyna.recording = False
    try:
        return evaluate_policy(cfg, TensorDictSequential(planner, dyna), seed)
    finally:
        dyna.recording = True
