"""What the DQN example needs beyond the library (:mod:`gats_rl.trainers.loop`, the loop of
``gats-rl dqn``): the config switch between Goldfish and Atari (the phase timings are
:func:`gats_rl.trainers.loop.log_phase_timings`).
"""

from __future__ import annotations

from pathlib import Path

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

