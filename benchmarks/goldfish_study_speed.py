"""The Goldfish study's speed, this code against a baseline checkout, in the same run.

Each round times, in a fresh subprocess per code tree (1 thread), the study's table engine
on the paper's 7 agents x 5 seeds for ``--steps`` steps with updates from step
``--learning-starts``, one process group at a time as ``study.workers: 2`` splits them
(``split_agents``). Rounds alternate baseline / current; the ratio is per round.
Prints a table and writes ``benchmarks/results/goldfish_study_speed.json``.

    git archive <ref> | tar -x -C /tmp/base          # the baseline code
    OMP_NUM_THREADS=1 python benchmarks/goldfish_study_speed.py --baseline /tmp/base [--preset goldfish_study]
    OMP_NUM_THREADS=1 python benchmarks/goldfish_study_speed.py --engines table compiled   # two engines, this code
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from _common import default_out, make_parser, write_results

ROOT = Path(__file__).resolve().parents[1]

SNIPPET = r"""
import json, sys, time, torch
torch.set_num_threads(1)
from gats_rl.config import load_config
from gats_rl.study.agents import parse_agents
from gats_rl.study.engines import run_agents
from gats_rl.study.runner import split_agents
preset, steps, starts, engine = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = load_config(preset, overrides=[f"study.steps={steps}", "study.eval_every=0", f"updates.learning_starts={starts}"]
                  + ([f"study.engine={engine}"] if engine != "-" else []))
groups = split_agents(parse_agents(cfg["study"]["agents"]), 2, "table")
out = []
for g in groups:
    t = time.perf_counter()
    run_agents(g, cfg, list(range(int(cfg["study"]["seeds"]))), progress=False)
    out.append({"agents": [a.name for a in g], "s": time.perf_counter() - t})
print(json.dumps(out))
"""


def run_tree(code_root: Path, preset: str, steps: int, starts: int, engine: str = "-") -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", SNIPPET, preset, str(steps), str(starts), engine], env=env, cwd=code_root,
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--baseline", help="root of the baseline checkout (e.g. from git archive)")
    ap.add_argument("--engines", nargs=2, metavar=("BASELINE", "CURRENT"),
                    help="instead of --baseline: this code on two study.engine values (e.g. table compiled)")
    ap.add_argument("--preset", default="goldfish_study")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--learning-starts", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=default_out("goldfish_study_speed"))
    args = ap.parse_args()
    if (args.baseline is None) == (args.engines is None):
        ap.error("give --baseline DIR or --engines BASELINE CURRENT")
    base_root, (base_engine, cur_engine) = (Path(args.baseline), ("-", "-")) if args.baseline else (ROOT, args.engines)
    rounds = []
    for r in range(args.rounds):
        # (a first compiled run compiles numba's cache: its own first call, not timed here)
        base = run_tree(base_root, args.preset, args.steps, args.learning_starts, base_engine)
        cur = run_tree(ROOT, args.preset, args.steps, args.learning_starts, cur_engine)
        rounds.append({"baseline": base, "current": cur})
        print(f"round {r + 1}: " + ", ".join(f"group {i + 1} {b['s']:.1f} s -> {c['s']:.1f} s"
                                              for i, (b, c) in enumerate(zip(base, cur))), flush=True)
    print(f"\n{args.preset}, {args.steps} steps per group, updates from step {args.learning_starts}, 1 thread")
    print(f"{'group':<48} {'baseline steps/s':>17} {'current steps/s':>16} {'speed-up (per round)':>22}")
    rows = []
    for i, group in enumerate(rounds[0]["current"]):
        b = [rd["baseline"][i]["s"] for rd in rounds]
        c = [rd["current"][i]["s"] for rd in rounds]
        ratios = [x / y for x, y in zip(b, c)]
        row = {"agents": group["agents"], "baseline_steps_per_s": args.steps / statistics.median(b),
               "current_steps_per_s": args.steps / statistics.median(c), "speedup_median": statistics.median(ratios),
               "speedup_min": min(ratios), "speedup_max": max(ratios)}
        rows.append(row)
        print(f"{', '.join(group['agents']):<48} {row['baseline_steps_per_s']:>17.0f} {row['current_steps_per_s']:>16.0f} "
              f"{row['speedup_median']:>8.2f}x ({row['speedup_min']:.2f}-{row['speedup_max']:.2f})")
    slow_b = max(r["baseline_steps_per_s"] ** -1 for r in rows)
    slow_c = max(r["current_steps_per_s"] ** -1 for r in rows)
    print(f"slowest group, projected to 2.1M steps: baseline {slow_b * 2.1e6 / 60:.1f} min, "
          f"current {slow_c * 2.1e6 / 60:.1f} min (each group alone on a core)")
    write_results(args.out, {"preset": args.preset, "steps": args.steps, "learning_starts": args.learning_starts,
                             "baseline": str(args.baseline) if args.baseline else None, "engines": args.engines,
                             "rows": rows, "rounds": rounds})


if __name__ == "__main__":
    main()
