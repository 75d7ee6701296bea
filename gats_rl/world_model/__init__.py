"""The GATS world model (GDM + RP) as a learned whole: the one learner and update step
used offline and online (:mod:`learner`), evaluation (:mod:`evaluate`) and figures
(:mod:`plots`). The networks are in :mod:`gats_rl.models`, the losses in
:mod:`gats_rl.objectives`, the env the planner steps in :mod:`gats_rl.envs.gdm_env`."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.world_model.evaluate import evaluate_gdm, plot_rollouts, rollout_grid_size
from gats_rl.world_model.learner import (
    AUTOCAST_DTYPES,
    WorldModelLearner,
    autocast_context,
    build_world_model,
    export_world_model,
    load_world_model,
)
from gats_rl.world_model.plots import plot_training_curves, read_scalar_csv

__all__ = [
    "AUTOCAST_DTYPES",
    "WorldModelLearner",
    "autocast_context",
    "build_world_model",
    "evaluate_gdm",
    "export_world_model",
    "load_world_model",
    "plot_rollouts",
    "plot_training_curves",
    "read_scalar_csv",
    "rollout_grid_size",
]
