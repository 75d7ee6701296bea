"""Goldfish speed: batched env and planner vs plain-Python references, and the study's time.

  (1) env steps/s: ``GoldfishEnv`` (batch ``[B]``, TorchRL ``step_and_maybe_reset``) vs a
      plain-Python gridworld loop over the same B fish;
  (2) planner decisions/s per depth: ``TreeSearchPolicy`` on ``TrueModelEnv`` with the
      transposition merge, B fish planned at once, vs a plain-Python depth-first search
      (same model, same Q network called once per leaf), per fish;
  (3) the quick study's wall time (``gats-rl goldfish`` defaults), unless ``--no-study``.

Writes ``benchmarks/results/goldfish.json``.

    OMP_NUM_THREADS=1 python benchmarks/goldfish.py [--batch 35] [--depths 1 2 4 10]
"""

from __future__ import annotations

import time

import torch
from _common import Column, Table, default_out, make_parser, median_time, print_table, write_results

from gats_rl.envs import ACTION_DELTAS, GoldfishEnv, GoldfishLayout, TrueModelEnv
from gats_rl.models import make_mlp_q_network
from gats_rl.planners import TreeSearchPolicy


def timeit(fn, seconds=2.0, min_runs=3):
    return median_time(fn, min_runs, min_seconds=seconds)


def bench_env(batch, steps=500):
    env = GoldfishEnv(batch_size=[batch])
    td = env.reset()

    def run():
        nonlocal td
        for _ in range(steps):
            td["action"] = torch.randint(4, (batch,))
            _, td = env.step_and_maybe_reset(td)

    t_env = timeit(run) / (steps * batch)
    layout = GoldfishLayout()
    sharks = set(layout.shark_cells)
    pos = [list(layout.start) for _ in range(batch)]
    import random

    rng = random.Random(0)

    def run_py():
        for _ in range(steps):
            for p in pos:
                dx, dy = ACTION_DELTAS[rng.randrange(4)]
                p[0] = min(max(p[0] + dx, 0), layout.width - 1)
                p[1] = min(max(p[1] + dy, 0), layout.height - 1)
                if tuple(p) == layout.bucket or tuple(p) in sharks:
                    p[0], p[1] = layout.start

    t_py = timeit(run_py) / (steps * batch)
    return {"env_steps_per_s": 1 / t_env, "python_steps_per_s": 1 / t_py}


def python_search(layout, q, x, y, depth, gamma):
    """Plain-Python depth-first full-tree search (the reference); Q called once per leaf."""
    sharks = set(layout.shark_cells)
    scale = (layout.width - 1, layout.height - 1)

    def value(px, py, d):
        if d == 0:
            obs = torch.tensor([[px / scale[0], py / scale[1]]])
            return float(q(obs).max())
        best = -float("inf")
        for dx, dy in ACTION_DELTAS:
            nx, ny = min(max(px + dx, 0), layout.width - 1), min(max(py + dy, 0), layout.height - 1)
            if (nx, ny) == layout.bucket:
                v = layout.bucket_reward
            elif (nx, ny) in sharks:
                v = layout.shark_reward
            else:
                v = -layout.step_cost + gamma * value(nx, ny, d - 1)
            best = max(best, v)
        return best

    return value(x, y, depth)


def bench_planner(batch, depths, py_budget_s):
    layout = GoldfishLayout()
    real = GoldfishEnv(layout, batch_size=[batch])
    q = make_mlp_q_network(real.action_spec, in_features=2, num_cells=[50], in_keys=("observation",))
    net = q.module[0].module
    model = TrueModelEnv.from_goldfish(layout)
    td = real.reset()
    td["position"] = torch.stack([torch.randint(0, 10, (batch,)), torch.randint(0, 9, (batch,))], -1)
    td["observation"] = td["position"].float() / 9
    rows = []
    table = Table(PLANNER_COLUMNS, title=f"planner, {batch} fish per call:")
    table.header()
    for depth in depths:
        policy = TreeSearchPolicy(model, q, depth=depth, gamma=0.99, transposition_key="position")
        t = timeit(lambda policy=policy: policy(td.clone()))
        row = {"depth": depth, "batch": batch, "planner_decisions_per_s": batch / t, "planner_ms_per_call": t * 1e3}
        # Plain Python: 4^depth leaves per fish; skip where one fish would exceed the budget.
        if depth <= 6:
            x, y = (int(v) for v in td["position"][0])
            with torch.no_grad():
                t0 = time.perf_counter()
                python_search(layout, net, x, y, depth, 0.99)
                one = time.perf_counter() - t0
            row["python_decisions_per_s"] = 1 / one
            row["speedup"] = (batch / t) / (1 / one)
        else:
            # extrapolate from depth 6 by the leaf count
            base = next(r for r in rows if r["depth"] == max(d for d in depths if d <= 6))
            est = (1 / base["python_decisions_per_s"]) * 4 ** (depth - base["depth"])
            row["python_decisions_per_s_estimated"] = 1 / est
            row["speedup_estimated"] = (batch / t) * est
        rows.append(row)
        table.row(row)
    return rows


def _python_cell(row):
    if "python_decisions_per_s" in row:
        return f"{row['python_decisions_per_s']:.3f}"
    return f"{row['python_decisions_per_s_estimated']:.3f} (est.)"


def _speedup_cell(row):
    if "speedup" in row:
        return f"{row['speedup']:,.0f}x"
    return f"{row['speedup_estimated']:,.0f}x"


PLANNER_COLUMNS = [
    Column("depth", "depth", "d"),
    Column("planner decisions/s", "planner_decisions_per_s", ".1f"),
    Column("ms per call", "planner_ms_per_call", ".2f"),
    Column("plain-Python decisions/s", _python_cell),
    Column("speed-up", _speedup_cell, width=10),
]
ENV_COLUMNS = [
    Column("batch", "batch", "d"),
    Column("GoldfishEnv fish-steps/s", "env_steps_per_s", ",.0f"),
    Column("plain Python fish-steps/s", "python_steps_per_s", ",.0f"),
    Column("ratio", lambda r: r["env_steps_per_s"] / r["python_steps_per_s"], ".3f", 7),
]


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--batch", type=int, default=35, help="fish planned at once (the study: 7 agents x 5 seeds)")
    ap.add_argument("--depths", type=int, nargs="+", default=[1, 2, 4, 6, 10])
    ap.add_argument("--python-budget-s", type=float, default=30.0)
    ap.add_argument("--no-study", action="store_true")
    ap.add_argument("--out", default=default_out("goldfish"))
    args = ap.parse_args()
    torch.manual_seed(0)
    env = bench_env(args.batch)
    print_table([{"batch": args.batch, **env}], ENV_COLUMNS, title="env, batched vs plain Python:")
    rows = bench_planner(args.batch, args.depths, args.python_budget_s)
    study = None
    if not args.no_study:
        import tempfile

        from gats_rl.config import load_config
        from gats_rl.trainers.goldfish_study import run_study

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            run_study(load_config("goldfish_study_quick"), d, progress=False)
            study = time.perf_counter() - t0
        print(f"quick study (goldfish_study_quick): {study:.0f} s")
    write_results(args.out, {"env": env, "planner": rows, "quick_study_s": study})


if __name__ == "__main__":
    main()
