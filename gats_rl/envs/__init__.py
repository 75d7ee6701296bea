"""Environments: the real ones (Atari with DQN preprocessing, the Goldfish gridworld)
and the two model envs the planner searches on (:class:`TrueModelEnv`, any exact
deterministic model, and :class:`AtariTrueModelEnv`, the Atari emulator itself;
:class:`GATSWorldModelEnv`, the learned GDM + RP)."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.envs.atari import (
    REDUCED_ACTION_SETS,
    AtariEnv,
    atari_game_info,
    available_games,
    make_atari_env,
)
from gats_rl.envs.atari_true_model import AtariEmulatorModel, AtariTrueModelEnv
from gats_rl.envs.gdm_env import GATSWorldModelEnv
from gats_rl.envs.goldfish import ACTION_DELTAS, ACTION_NAMES, GoldfishEnv, GoldfishLayout
from gats_rl.envs.true_model import GoldfishTrueModel, TrueModelEnv

__all__ = [
    "AtariEnv",
    "make_atari_env",
    "atari_game_info",
    "available_games",
    "REDUCED_ACTION_SETS",
    "GoldfishEnv",
    "GoldfishLayout",
    "ACTION_NAMES",
    "ACTION_DELTAS",
    "TrueModelEnv",
    "GoldfishTrueModel",
    "GATSWorldModelEnv",
    "AtariTrueModelEnv",
    "AtariEmulatorModel",
]
