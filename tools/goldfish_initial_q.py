"""The initial Q of a Goldfish study's seeds next to how far each member's Q later diverged
(issue 27: what decides which GATS seeds' Q diverges on true transitions).

For each run folder: its members rebuilt as the study builds them (``_Setup``, so
``study.init_q_offset`` and the seeds are the run's own), their initial Q over the live
cells against Q*, and each member's e_Q at ``--step`` from the run's ``errors.csv``. Prints
one row per seed (the initial Q is the same for every agent of a seed), then per agent the
Spearman rank correlation, over all seeds of all runs given, between the initial optimism
(the mean over live cells of max_a Q - V*) and e_Q at the step.

    python tools/goldfish_initial_q.py RUN [RUN ...] [--step 300000]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gats_rl.config import load_config  # noqa: E402
from gats_rl.study.agents import parse_agents  # noqa: E402
from gats_rl.study.engines import _Setup  # noqa: E402


def initial_q(run: Path) -> dict[int, dict]:
    """seed -> {"optimism": mean_s max_a Q - V*, "mean_max_q", "greedy": counts per action}."""
    cfg = load_config(run / "config.yaml")
    seed0 = int(cfg.get("seed", 0))
    seeds = list(range(seed0, seed0 + int(cfg["study"]["seeds"])))
    agents = parse_agents(cfg["study"]["agents"])[:1]  # (one agent: every agent of a seed starts alike)
    setup = _Setup(agents, cfg, seeds)
    cells = setup.cells
    obs = setup.env.observation_from_position(cells).to(setup.dtype)
    with torch.no_grad():
        q = setup.ensemble.all_members(obs).double()  # [K, C, A]
    v_star = setup.q_star_cells.double().amax(-1)  # [C]
    best = q.amax(-1)
    out = {}
    for k, seed in enumerate(seeds):
        out[seed] = {"optimism": float((best[k] - v_star).mean()), "mean_max_q": float(best[k].mean()),
                     "greedy": torch.bincount(q[k].argmax(-1), minlength=q.shape[-1]).tolist()}
    return out


def e_q_at(run: Path, step: int) -> dict[tuple[str, int], float]:
    with open(run / "errors.csv") as f:
        rows = {(r["agent"], int(r["seed"])): float(r["e_q"]) for r in csv.DictReader(f) if int(r["step"]) == step}
    if not rows:
        raise ValueError(f"{run}/errors.csv has no row at step {step}")
    return rows


def spearman(a: list[float], b: list[float]) -> float:
    """Spearman's rank correlation (ranks by sort order; ties are not averaged)."""
    def ranks(v):
        r = torch.empty(len(v), dtype=torch.float64)
        r[torch.tensor(v, dtype=torch.float64).argsort(stable=True)] = torch.arange(len(v), dtype=torch.float64)
        return r
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.square().sum() * rb.square().sum()).sqrt())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--step", type=int, default=300000, help="the step whose e_Q is read (default 300,000)")
    args = ap.parse_args(argv)
    seeds, errors = {}, {}
    for run in args.runs:
        found = initial_q(run)
        again = sorted(set(found) & set(seeds))
        if again:  # (a seed's row pairs its initial Q with its e_Q: two runs of one seed would mix)
            raise ValueError(f"{run}: seeds {again} are in an earlier run too; give runs of distinct seeds")
        seeds.update(found)
        errors.update(e_q_at(run, args.step))
    agents = sorted({a for a, _ in errors})
    print("| seed | initial mean max_a Q − V* | initial mean max_a Q | initial greedy moves (by action index) | "
          + " | ".join(f"{a}: e_Q at {args.step:,}" for a in agents) + " |")
    print("|---" * (4 + len(agents)) + "|")
    for seed in sorted(seeds):
        s = seeds[seed]
        cells = [f"{errors[(a, seed)]:.3g}" if (a, seed) in errors else "—" for a in agents]
        print(f"| {seed} | {s['optimism']:.2f} | {s['mean_max_q']:.2f} | {s['greedy']} | " + " | ".join(cells) + " |")
    print()
    for a in agents:
        pairs = [(seeds[s]["optimism"], errors[(a, s)]) for s in sorted(seeds) if (a, s) in errors]
        if len(pairs) > 2:
            print(f"{a}: Spearman(initial optimism, e_Q at {args.step:,}) = "
                  f"{spearman(*map(list, zip(*pairs))):.2f} over {len(pairs)} seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
