"""Goldfish speed: batched env and planner vs plain-Python references, and the study's time.

  (1) env steps/s: ``GoldfishEnv`` (batch ``[B]``, TorchRL ``step_and_maybe_reset``) vs a
      plain-Python gridworld loop over the same B fish;
  (2) planner decisions/s per depth: ``TreeSearchPolicy`` on ``TrueModelEnv`` with the
      transposition merge, B fish planned at once, against two plain-Python searches for
      the same B fish (same model, the same bare Q network called once per leaf evaluated):
      the fair baseline *merges* equal positions per level (memoises the value of
      (position, remaining depth), shared by the batch as the planner's merge is); the old
      one does not (the full 4^depth tree per fish; timed where it fits
      ``--python-budget-s``, else extrapolated by its measured growth per level).
      Planner and baselines are timed interleaved (a warm-up, then ``--repeats`` rounds);
      medians with min-max, speed-ups as per-round ratios;
  (3) the study's step (plan + env + replay + update, one agent's ``--seeds`` seeds as one
      ensemble, the study's preset with updates from step 200): steps/s of the reference
      ``tree`` engine (``TreeSearchPolicy`` on ``TrueModelEnv``, ``GoldfishEnv.step``,
      TensorDict replay) and of the ``table`` engine, interleaved rounds, per agent of
      ``--study-agents`` (default GATS-4 and GATS-10); the speed-up is the per-round ratio;
  (4) the quick study's wall time (``gats-rl goldfish`` defaults), unless ``--no-study``.

Writes ``benchmarks/results/goldfish.json``.

    OMP_NUM_THREADS=1 python benchmarks/goldfish.py [--batch 35] [--depths 1 2 4 6 10] [--repeats 5]
        [--study-agents gats-4 gats-10] [--seeds 5] [--tree-steps 600] [--table-steps 20000] [--no-study]
"""

from __future__ import annotations

import statistics
import time

import torch
from _common import (
    Column,
    Table,
    default_out,
    interleaved_times,
    make_parser,
    median_time,
    paired_ratios,
    print_table,
    spread_cell,
    summary,
    write_results,
)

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


def python_plan(layout, q, roots, depth, gamma, merge=True):
    """Plain-Python depth-limited search for a batch of roots: each root's action values.

    ``merge=True`` (the fair baseline): equal positions are merged per level, i.e. the value
    of ``(position, remaining depth)`` is memoised for the call, shared by all the roots as
    the planner's transposition merge is shared across its batch; Q is called once per
    distinct leaf position. ``merge=False`` (the old baseline): the same search without the
    memo, the full 4^depth tree per root; Q called once per leaf. Both call the same bare Q
    network on a ``[1, 2]`` observation, one call per leaf evaluated."""
    sharks = set(layout.shark_cells)
    bucket = tuple(layout.bucket)
    xmax, ymax = layout.width - 1, layout.height - 1
    step_cost, bucket_r, shark_r = layout.step_cost, layout.bucket_reward, layout.shark_reward
    memo = {}

    def action_values(px, py, d):  # d >= 1: remaining depth at this node
        out = []
        for dx, dy in ACTION_DELTAS:
            nx, ny = min(max(px + dx, 0), xmax), min(max(py + dy, 0), ymax)
            if (nx, ny) == bucket:
                out.append(bucket_r)
            elif (nx, ny) in sharks:
                out.append(shark_r)
            else:
                out.append(-step_cost + gamma * value(nx, ny, d - 1))
        return out

    def value(px, py, d):
        if merge:
            v = memo.get((px, py, d))
            if v is not None:
                return v
        if d == 0:
            v = float(q(torch.tensor([[px / xmax, py / ymax]])).max())
        else:
            v = max(action_values(px, py, d))
        if merge:
            memo[(px, py, d)] = v
        return v

    return [action_values(x, y, depth) for x, y in roots]


def bench_planner(batch, depths, repeats, py_budget_s, min_sample_s=0.2):
    layout = GoldfishLayout()
    real = GoldfishEnv(layout, batch_size=[batch])
    q = make_mlp_q_network(real.action_spec, in_features=2, num_cells=[50], in_keys=("observation",))
    net = q.module[0].module
    model = TrueModelEnv.from_goldfish(layout)
    td = real.reset()
    td["position"] = torch.stack([torch.randint(0, 10, (batch,)), torch.randint(0, 9, (batch,))], -1)
    td["observation"] = td["position"].float() / 9
    roots = [tuple(int(v) for v in p) for p in td["position"]]
    rows = []
    unmerged = {}  # depth -> measured seconds per call (whole batch), for extrapolating
    table = Table(PLANNER_COLUMNS, title=f"planner, {batch} fish per call (median (min-max) of {repeats} "
                                         "interleaved rounds):")
    table.header()

    def plan_py(depth, merge):
        def run():
            with torch.no_grad():
                return python_plan(layout, net, roots, depth, 0.99, merge)
        return run

    def measure_unmerged_anchor(depth):
        samples = interleaved_times({"u": plan_py(depth, False)}, repeats, budget_s={"u": py_budget_s})["u"]
        unmerged[depth] = statistics.median(samples)

    def unmerged_estimate(depth):
        """(seconds per call, per-level growth) extrapolated from the deepest measured depth."""
        done = sorted(unmerged)
        growth = 4.0  # leaves per level without terminals; measured below where two depths exist
        if len(done) >= 2:
            (d0, t0), (d1, t1) = (done[-2], unmerged[done[-2]]), (done[-1], unmerged[done[-1]])
            growth = (t1 / t0) ** (1 / (d1 - d0))
        base = max((d for d in done if d <= depth), default=done[-1])
        return unmerged[base] * growth ** (depth - base), growth, base

    for depth in depths:
        policy = TreeSearchPolicy(model, q, depth=depth, gamma=0.99, transposition_key="position")
        # The fair baseline computes what the planner computes: check it once.
        with torch.no_grad():
            ref = torch.tensor(python_plan(layout, net, roots, depth, 0.99, True))
        got = policy(td.clone())["plan_value"]
        if not torch.allclose(got, ref.to(got.dtype), atol=1e-4):
            raise AssertionError(f"depth {depth}: merged Python search and planner disagree "
                                 f"(max |diff| {float((got - ref).abs().max()):.2e})")
        cases = {"planner": lambda policy=policy: policy(td.clone()), "merged": plan_py(depth, True)}
        if not unmerged and depth > 6:  # nothing measured to extrapolate from (e.g. --depths 10)
            measure_unmerged_anchor(5)
            measure_unmerged_anchor(6)
        est = growth = base = None
        if unmerged:
            est, growth, base = unmerged_estimate(depth)
        if (est is None and depth <= 6) or (est is not None and est * (1 + repeats) <= py_budget_s):
            cases["unmerged"] = plan_py(depth, False)
        samples = interleaved_times(cases, repeats, min_sample_s=min_sample_s, budget_s={"unmerged": py_budget_s})
        planner, merged = samples["planner"], samples["merged"]
        row = {
            "depth": depth, "batch": batch,
            "planner_s": summary(planner), "planner_decisions_per_s": batch / statistics.median(planner),
            "python_merged_s": summary(merged),
            "python_merged_decisions_per_s": batch / statistics.median(merged),
            "speedup_vs_merged": paired_ratios(merged, planner),
        }
        if "unmerged" in samples:
            u = samples["unmerged"]
            unmerged[depth] = statistics.median(u)
            row["python_unmerged_s"] = summary(u)
            row["python_unmerged_decisions_per_s"] = batch / statistics.median(u)
            row["speedup_vs_unmerged"] = paired_ratios(u, planner[: len(u)])
        else:
            est, growth, base = unmerged_estimate(depth)
            row["python_unmerged_s_estimated"] = est
            row["python_unmerged_decisions_per_s_estimated"] = batch / est
            row["speedup_vs_unmerged_estimated"] = est / statistics.median(planner)
            row["unmerged_extrapolated_from"] = {"depth": base, "seconds": unmerged[base], "growth_per_level": growth}
        rows.append(row)
        table.row(row)
    return rows


def bench_study_step(agent_names, seeds, repeats, tree_steps, table_steps):
    """Seconds per study step of each engine, for each agent alone (its seeds as one ensemble)."""
    from gats_rl.config import load_config
    from gats_rl.study import parse_agents, run_agents

    rows = []
    table = Table(STUDY_COLUMNS, title=f"study step, {seeds} seeds per agent (median (min-max) of {repeats} "
                                       "interleaved rounds):")
    table.header()
    for agent in parse_agents(agent_names):
        def case(engine, steps, agent=agent):
            cfg = load_config("goldfish_study", [f"study.steps={steps}", "updates.learning_starts=200",
                                                 "study.eval_every=0"])

            def run():
                t0 = time.perf_counter()
                run_agents([agent], cfg, list(range(seeds)), progress=False, engine=engine)
                return (time.perf_counter() - t0) / steps
            return run

        tree, fast = case("tree", tree_steps), case("table", table_steps)
        per_step = {"tree": [], "table": []}
        tree()  # warm-up (imports, allocator)
        fast()
        for _ in range(repeats):
            per_step["tree"].append(tree())
            per_step["table"].append(fast())
        row = {
            "agent": agent.name, "seeds": seeds, "tree_steps": tree_steps, "table_steps": table_steps,
            "tree_s_per_step": summary(per_step["tree"]), "table_s_per_step": summary(per_step["table"]),
            "tree_steps_per_s": 1 / statistics.median(per_step["tree"]),
            "table_steps_per_s": 1 / statistics.median(per_step["table"]),
            "speedup": paired_ratios(per_step["tree"], per_step["table"]),
        }
        rows.append(row)
        table.row(row)
    return rows


STUDY_COLUMNS = [
    Column("agent", "agent", "s", 8),
    Column("tree ms/step", lambda r: spread_cell(r["tree_s_per_step"], ".2f", 1e3), width=20),
    Column("tree steps/s", "tree_steps_per_s", ",.0f"),
    Column("table ms/step", lambda r: spread_cell(r["table_s_per_step"], ".3f", 1e3), width=22),
    Column("table steps/s", "table_steps_per_s", ",.0f"),
    Column("speed-up", lambda r: spread_cell(r["speedup"], ".1f"), width=18),
]


def _num(x):
    return f"{x:,.0f}" if x >= 100 else f"{x:.3g}"


def _unmerged_cell(row):
    if "python_unmerged_decisions_per_s" in row:
        return _num(row["python_unmerged_decisions_per_s"])
    return f"{_num(row['python_unmerged_decisions_per_s_estimated'])} (est.)"


def _unmerged_speedup_cell(row):
    if "speedup_vs_unmerged" in row:
        s = row["speedup_vs_unmerged"]
        return f"{_num(s['median'])} ({_num(s['min'])}-{_num(s['max'])})"
    return f"~{_num(row['speedup_vs_unmerged_estimated'])} (est.)"


PLANNER_COLUMNS = [
    Column("depth", "depth", "d"),
    Column("planner ms/call", lambda r: spread_cell(r["planner_s"], ".2f", 1e3), width=18),
    Column("planner dec/s", "planner_decisions_per_s", ",.0f"),
    Column("merged-Python ms/call", lambda r: spread_cell(r["python_merged_s"], ".2f", 1e3), width=20),
    Column("merged dec/s", "python_merged_decisions_per_s", ",.0f"),
    Column("speed-up vs merged", lambda r: spread_cell(r["speedup_vs_merged"], ".2f"), width=18),
    Column("unmerged dec/s", _unmerged_cell, width=14),
    Column("speed-up vs unmerged", _unmerged_speedup_cell, width=20),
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
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds per depth (after a warm-up)")
    ap.add_argument("--python-budget-s", type=float, default=30.0,
                    help="time the unmerged Python search at a depth only if its warm-up + repeats are "
                         "estimated to fit this (seconds); deeper, it is extrapolated")
    ap.add_argument("--study-agents", nargs="+", default=["gats-4", "gats-10"])
    ap.add_argument("--seeds", type=int, default=5, help="seeds per agent in the study-step rows")
    ap.add_argument("--tree-steps", type=int, default=600, help="steps per timed run of the tree engine")
    ap.add_argument("--table-steps", type=int, default=20000, help="steps per timed run of the table engine")
    ap.add_argument("--study-repeats", type=int, default=3)
    ap.add_argument("--no-study", action="store_true")
    ap.add_argument("--out", default=default_out("goldfish"))
    args = ap.parse_args()
    torch.manual_seed(0)
    env = bench_env(args.batch)
    print_table([{"batch": args.batch, **env}], ENV_COLUMNS, title="env, batched vs plain Python:")
    rows = bench_planner(args.batch, args.depths, args.repeats, args.python_budget_s)
    steps = bench_study_step(args.study_agents, args.seeds, args.study_repeats, args.tree_steps, args.table_steps)
    study = None
    if not args.no_study:
        import tempfile

        from gats_rl.config import load_config
        from gats_rl.study import run_study

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            run_study(load_config("goldfish_study_quick"), d, progress=False)
            study = time.perf_counter() - t0
        print(f"quick study (goldfish_study_quick): {study:.0f} s")
    write_results(args.out, {"env": env, "planner": rows, "planner_repeats": args.repeats, "study_step": steps,
                             "quick_study_s": study})


if __name__ == "__main__":
    main()
