"""Environments: Atari games with DQN preprocessing and the Goldfish gridworld."""

from gats_rl.envs.atari import (
    REDUCED_ACTION_SETS,
    AtariEnv,
    atari_game_info,
    available_games,
    make_atari_env,
)
from gats_rl.envs.goldfish import ACTION_DELTAS, ACTION_NAMES, GoldfishEnv, GoldfishLayout
from gats_rl.envs.model_based import GoldfishTrueModel, TrueModelEnv
from gats_rl.envs.world_model import GATSWorldModelEnv, frames_to_uint8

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
    "frames_to_uint8",
]
