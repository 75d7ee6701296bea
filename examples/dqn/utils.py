"""What the DQN example needs beyond the library's builders
(:mod:`gats_rl.trainers.builders`, shared with ``gats-rl dqn``): the config switch,
the logger of a fresh run folder, and episode logging.
"""

from __future__ import annotations

from pathlib import Path

from torchrl.record.loggers import generate_exp_name, get_logger

from gats_rl.config import load_config

HERE = Path(__file__).resolve().parent


def override_value(argv: list[str], key: str) -> str | None:
    """The value the last ``key=value`` of ``argv`` gives ``key``, or None."""
    values = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith(f"{key}=")]
    return values[-1] if values else None


def load_example_config(argv: list[str]) -> dict:
    """``config.yaml`` (Goldfish), or ``config_atari.yaml`` when ``env.name=<Atari game>`` is given, with ``argv``'s overrides.

    (An override cannot change which preset ``defaults:`` names, so the Atari settings are a second file.)"""
    name = override_value(argv, "env.name")
    path = HERE / ("config.yaml" if name in (None, "goldfish") else "config_atari.yaml")
    return load_config(path, argv)


def make_logger(cfg: dict, algorithm: str):
    """The ``torchrl.record.loggers`` logger of ``cfg["logger"]`` (CSV by default) in a fresh folder under ``log_dir``."""
    lcfg = cfg["logger"]
    name = generate_exp_name(algorithm, lcfg.get("exp_name", algorithm.lower()))
    return get_logger(lcfg.get("backend") or "csv", logger_name=str(lcfg.get("log_dir", "runs")), experiment_name=name)


def log_episodes(logger, data, frames: int) -> None:
    """Logs the mean return of the episodes that ended in the batch ``data``, if any."""
    done = data["next", "done"].reshape(-1)
    if done.any():
        logger.log_scalar("train/episode_return", float(data["next", "episode_reward"].reshape(-1)[done].mean()), frames)


def log_means(logger, frames: int, scalars: dict[str, list]) -> None:
    """Logs the mean of each non-empty list of values (floats or 0-d tensors) under its name."""
    for name, values in scalars.items():
        if values:
            logger.log_scalar(name, sum(float(v) for v in values) / len(values), frames)
