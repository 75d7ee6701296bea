"""What the GATS example needs beyond the library (:mod:`gats_rl.trainers.loop`, the loop
of ``gats-rl gats``): the config switch between the exact Goldfish model and the learned
Pong world model (the phase timings are
:func:`gats_rl.trainers.loop.log_phase_timings`).
"""

from __future__ import annotations

from pathlib import Path

from gats_rl.config import load_config

HERE = Path(__file__).resolve().parent


def load_example_config(argv: list[str]) -> dict:
    """``config.yaml`` (Goldfish, exact model), or ``config_gdm.yaml`` (Pong, learned GDM) when
    ``planner.model=gdm`` is given, with ``argv``'s overrides."""
    models = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith("planner.model=")]
    gdm = bool(models) and models[-1] == "gdm"
    return load_config(HERE / ("config_gdm.yaml" if gdm else "config.yaml"), argv)

