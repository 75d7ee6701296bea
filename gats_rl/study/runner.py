"""The Goldfish study's run: agents split over worker processes (one thread each), every
agent's seeds as one batched ensemble (:mod:`gats_rl.study.engines`), then the CSVs and
the report (:mod:`gats_rl.study.report`)."""

from __future__ import annotations

import csv
import pickle
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from gats_rl._processes import run_as_child
from gats_rl.schema import validate_config
from gats_rl.study.agents import StudyAgent, parse_agents
from gats_rl.study.engines import check_study, run_agents
from gats_rl.study.report import report_study, write_episodes, write_snapshots
from gats_rl.trainers.run import RunFolder

__all__ = ["run_study", "split_agents"]


def split_agents(agents: list[StudyAgent], workers: int, engine: str = "table") -> list[list[StudyAgent]]:
    """Groups for ``workers`` processes, each as costly per step as can be. With the
    tree engine the deepest agent alone sets a group's levels per step, so agents go,
    deepest first, to the group with the fewest levels so far; with the table engine a
    step costs about the same per agent, twice that for a Dyna-Q agent (its draws)."""
    workers = max(1, min(workers, len(agents)))
    groups = [[] for _ in range(workers)]
    cost = [0.0] * workers
    if engine == "table":
        order = sorted(agents, key=lambda a: (-a.simulations, not a.dyna, -a.depth))
    else:
        order = sorted(agents, key=lambda a: (-a.simulations, -a.full_depth))
    for agent in order:
        i = min(range(workers), key=lambda j: cost[j])
        groups[i].append(agent)
        if engine == "table":  # a UCT decision costs about 1/120 of a table step per simulation
            cost[i] += (2.0 if agent.dyna else 1.0) + agent.simulations / 120
        else:  # levels dominate a step; every member adds a little; UCT pays per simulation
            cost[i] = max(cost[i], agent.full_depth + 1) + 0.5 + agent.simulations
    return [g for g in groups if g]


def _run_group(index, agents, cfg, seeds, progress_queue, results):
    # A spawned worker (through gats_rl._processes.run_as_child, which ends it with the
    # study): one thread, so that two groups share 2 cores without contention. It sends
    # ("ok", index, result) or ("error", index, traceback) and ends.
    import traceback

    torch.set_num_threads(1)
    try:
        out = run_agents(pickle.loads(agents), cfg, seeds, progress=False, progress_queue=progress_queue)
    except BaseException:  # (reported to the study, which stops the other groups)
        results.put(("error", index, traceback.format_exc()))
        raise SystemExit(1) from None
    # As bytes by the plain pickler: multiprocessing's own would share the tensors' storage
    # through file descriptors that vanish with this process, which ends right after.
    results.put(("ok", index, pickle.dumps(out)))


def _run_groups(groups, cfg, seeds, progress: bool, steps: int, label: str) -> list[list[dict]]:
    """One spawned process per group; the parent draws one bar for all. A worker that dies
    or fails ends the study within a second with its agents and its error named, and the
    other workers are stopped: nothing hangs, nothing is left running."""
    import multiprocessing as mp
    import os
    import queue

    ctx = mp.get_context("spawn")
    updates, results = ctx.Queue(), ctx.Queue()
    # (the agents as bytes: unpickled only once the child's watchdog runs)
    procs = [ctx.Process(target=run_as_child, args=(os.getpid(), "gats_rl.study.runner:_run_group", i, pickle.dumps(g),
                                                    cfg, seeds, updates, results),
                         name=f"goldfish-study-{i}", daemon=True) for i, g in enumerate(groups)]
    names = [", ".join(a.name for a in g) for g in groups]
    parts: dict[int, list[dict]] = {}
    bar = tqdm(total=steps, desc=label, unit="step", disable=not progress, mininterval=1.0,
               bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]")
    try:
        for p in procs:
            p.start()
        while len(parts) < len(procs):
            try:
                while True:  # steps per seed, averaged over the groups running side by side
                    bar.update(updates.get_nowait() / len(procs))
            except queue.Empty:
                pass
            try:
                kind, i, payload = results.get(timeout=0.5)
            except queue.Empty:
                dead = [i for i, p in enumerate(procs) if i not in parts and p.exitcode is not None]
                if dead:
                    # (a result sent just before exiting may still be in the pipe)
                    try:
                        kind, i, payload = results.get(timeout=2.0)
                    except queue.Empty:
                        i = dead[0]
                        raise RuntimeError(f"the study's worker for {names[i]} died (exit code {procs[i].exitcode}: "
                                           f"killed, or out of memory?); the other groups were stopped") from None
                else:
                    continue
            if kind == "error":
                raise RuntimeError(f"the study's worker for {names[i]} failed; the other groups were stopped:\n{payload}")
            parts[i] = pickle.loads(payload)  # (from our own worker, through its pipe: not from disk)
    finally:
        bar.close()
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
    return [parts[i] for i in range(len(procs))]


def run_study(cfg: dict, out_dir: str | Path, *, progress: bool = True) -> dict:
    """Runs every agent of ``cfg["study"]["agents"]`` over ``cfg["study"]["seeds"]`` seeds and writes
    ``returns.csv`` (every episode), ``errors.csv``, and :func:`report_study`'s table,
    figures and summary under ``out_dir``."""
    validate_config(cfg)
    progress = progress and bool((cfg.get("logger") or {}).get("progress", True))  # logger.progress: false silences the bar
    scfg = cfg["study"]
    # Every setting checked before any process starts or any file is written.
    agents = parse_agents(scfg["agents"])
    engine = check_study(agents, cfg)
    run = RunFolder(out_dir, cfg)  # (a study writes no checkpoint, so it cannot resume yet)
    out = run.path
    # First, so that a study can be re-reported (`gats-rl goldfish --report`) from its files alone.
    run.write_config()
    seeds = list(range(int(cfg.get("seed", 0)), int(cfg.get("seed", 0)) + int(scfg["seeds"])))
    t0 = time.perf_counter()
    groups = split_agents(agents, int(scfg.get("workers", 1)), engine)
    if len(groups) == 1:
        # All agents in one batch: one search per step serves every depth.
        results = run_agents(agents, cfg, seeds, progress=progress)
    else:
        # One process per group (each a batch of its agents), one thread each: the
        # machine's cores run groups side by side.
        parts = _run_groups(groups, cfg, seeds, progress, int(scfg["steps"]), f"{len(agents)} agents x {len(seeds)} seeds")
        by_name = {r["agent"]: r for part in parts for r in part}
        results = [by_name[a.name] for a in agents]
    wall = time.perf_counter() - t0
    write_episodes(results, out / "returns.csv")
    write_snapshots(results, out / "snapshots.pt")
    with open(out / "errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "seed", "step", "e_q", "planner_error", "bound"])
        for res in results:
            for step, e_q, e_plan in res["errors"]:
                for seed, a, b in zip(res["seeds"], e_q, e_plan):
                    w.writerow([res["agent"], seed, step, f"{a:.6g}", f"{b:.6g}", f"{cfg['loss']['gamma'] ** res['depth'] * a:.6g}"])
    report = report_study(results, cfg, out, wall)
    return {"summary": report["summary"], "results": results, "table": report["table"],
            "console_table": report["console_table"], "out_dir": str(out)}
