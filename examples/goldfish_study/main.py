"""The paper's Goldfish study: GATS with the true model at several depths, with and
without Dyna-Q, several seeds each, trained side by side (see config.yaml).

    python examples/goldfish_study/main.py [key=value ...]    # e.g. study.agents=[dqn,gats-2] study.steps=50000

The library does the work: :func:`gats_rl.study.run_study` batches
every agent x seed as one ensemble (one search per step plans for all of them, each to
its own depth, on the exact model; ``study.engine=tree`` runs the reference
``TreeSearchPolicy`` instead of the table) and writes the curves, table and CSVs; this
script is what ``gats-rl goldfish`` runs, spelled out. Writes under ``out_dir``:
``returns.png`` (per agent: seeds, mean, bootstrap band), ``outcomes.png`` (bucket /
shark / timeout shares), ``errors.png`` (Proposition 1's bound vs the measured planner
error), ``table.md``, ``returns.csv`` (every episode), ``curves.csv``, ``errors.csv``,
``summary.json``, ``config.yaml`` and ``layout.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))

from goldfish_study_utils import plot_layout  # noqa: E402

from gats_rl.config import load_config  # noqa: E402
from gats_rl.envs.factory import goldfish_layout  # noqa: E402
from gats_rl.study import run_study  # noqa: E402


def main(argv=None):
    cfg = load_config(Path(__file__).parent / "config.yaml", argv if argv is not None else sys.argv[1:],
                      extra_keys=("out_dir",))  # the example's own key
    out = Path(cfg.pop("out_dir"))
    torch.set_num_threads(1)  # small networks: intra-op threads only add synchronisation
    out.mkdir(parents=True, exist_ok=True)
    plot_layout(out / "layout.png", goldfish_layout(cfg["env"]["goldfish"], cfg["loss"]["gamma"]))
    result = run_study(cfg, out, progress=bool(cfg["logger"].get("progress", True)))
    print(result["table"])
    print(f"figures: {out / 'returns.png'}, {out / 'outcomes.png'}, {out / 'errors.png'}")
    return result


if __name__ == "__main__":
    main()
