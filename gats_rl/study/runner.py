"""The Goldfish study's run: agents split over worker processes (one thread each), every
agent's seeds as one batched ensemble (:mod:`gats_rl.study.engines`), then the CSVs and
the report (:mod:`gats_rl.study.report`).

A study's run folder holds ``config.yaml``, a small ``checkpoint.pt`` (its config: what
``--resume`` checks) and one checkpoint per process group, ``checkpoints/group-<i>.pt``,
written atomically every ``study.checkpoint_every`` steps, at the end, and on SIGINT.
``run_study(..., resume=True)`` continues each group from its own checkpoint (a group
without one starts again) and gives the uninterrupted run's results, bit for bit; a
finished study resumed rewrites its outputs from its checkpoints."""

from __future__ import annotations

import csv
import pickle
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from gats_rl._processes import run_as_child
from gats_rl.checkpoint import (
    CheckpointError,
    atomic_save,
    check_config_compatible,
    crash_point,
    load_checkpoint,
)
from gats_rl.schema import absent_values, validate_config
from gats_rl.study.agents import StudyAgent, parse_agents
from gats_rl.study.engines import StudyInterrupted, _Stop, check_study, request_stop, run_agents
from gats_rl.study.report import report_study, write_episodes, write_snapshots
from gats_rl.trainers.run import RunFolder, stop_on_sigint

__all__ = ["run_study", "split_agents", "RESUMABLE_CHANGES", "group_checkpoint"]

#: Settings a resumed study may change: neither changes its results.
RESUMABLE_CHANGES = ("study.checkpoint_every", "logger.progress")


def group_checkpoint(run_dir: str | Path, index: int) -> Path:
    """Where process group ``index`` of a study keeps its checkpoint."""
    return Path(run_dir) / "checkpoints" / f"group-{index}.pt"


def _group_checkpoint_writer(path: Path, cfg: dict, names: list[str], seeds: list[int]):
    meta = {"kind": "goldfish_study_group", "config": cfg, "agents": names, "seeds": seeds}

    def write(state):
        atomic_save({**meta, **state}, path)
        crash_point("study_group_saved")  # (test hook: a kill right after a checkpoint)

    return write


def _check_group_checkpoint(path: Path, cfg: dict, names: list[str], seeds: list[int]) -> int:
    """Raises :class:`CheckpointError` (or ValueError) unless ``path`` is this group's checkpoint
    of this study; returns its step. Read with ``mmap``: its tensors are not loaded."""
    state = load_checkpoint(path, mmap=True)
    if state.get("kind") != "goldfish_study_group":
        raise CheckpointError(f"{path} is not a Goldfish study group's checkpoint")
    if state.get("agents") != names or state.get("seeds") != seeds:
        raise CheckpointError(f"{path} holds agents {state.get('agents')} with seeds {state.get('seeds')}, "
                              f"but this study's group has {names} with {seeds}")
    check_config_compatible(state["config"], cfg, mutable=RESUMABLE_CHANGES, added=absent_values())
    return int(state["step"])


def split_agents(agents: list[StudyAgent], workers: int, engine: str = "table") -> list[list[StudyAgent]]:
    """Groups for ``workers`` processes, each as costly per step as can be. With the
    tree engine the deepest agent alone sets a group's levels per step, so agents go,
    deepest first, to the group with the fewest levels so far; with the table engine a
    step costs about the same per agent, twice that for a Dyna-Q agent (its draws)."""
    workers = max(1, min(workers, len(agents)))
    groups = [[] for _ in range(workers)]
    cost = [0.0] * workers
    if engine != "tree":
        order = sorted(agents, key=lambda a: (-a.simulations, not a.dyna, -a.depth))
    else:
        order = sorted(agents, key=lambda a: (-a.simulations, -a.full_depth))
    for agent in order:
        i = min(range(workers), key=lambda j: cost[j])
        groups[i].append(agent)
        if engine != "tree":  # a UCT decision costs about 1/120 of a table step per simulation
            cost[i] += (2.0 if agent.dyna else 1.0) + agent.simulations / 120
        else:  # levels dominate a step; every member adds a little; UCT pays per simulation
            cost[i] = max(cost[i], agent.full_depth + 1) + 0.5 + agent.simulations
    return [g for g in groups if g]


def _run_group(index, agents, cfg, seeds, progress_queue, results, state_path=None, resume=False):
    # A spawned worker (through gats_rl._processes.run_as_child, which ends it with the
    # study): one thread, so that two groups share 2 cores without contention. It sends
    # ("ok", index, result), ("interrupted", index, step) or ("error", index, traceback).
    import signal
    import traceback

    # SIGINT (the terminal's, or the study's forwarded one) asks for a stop at a step's end,
    # after a checkpoint: never a KeyboardInterrupt in the middle of a save.
    signal.signal(signal.SIGINT, lambda *_: request_stop())
    torch.set_num_threads(1)
    try:
        agents = pickle.loads(agents)
        kwargs = {}
        if state_path is not None:
            path = Path(state_path)
            kwargs["checkpoint"] = _group_checkpoint_writer(path, cfg, [a.name for a in agents], list(seeds))
            if resume and path.exists():
                kwargs["resume"] = load_checkpoint(path, mmap=True)
        out = run_agents(agents, cfg, seeds, progress=False, progress_queue=progress_queue, **kwargs)
    except StudyInterrupted as stop:
        results.put(("interrupted", index, stop.step))
        raise SystemExit(130) from None
    except BaseException:  # (reported to the study, which stops the other groups)
        results.put(("error", index, traceback.format_exc()))
        raise SystemExit(1) from None
    # As bytes by the plain pickler: multiprocessing's own would share the tensors' storage
    # through file descriptors that vanish with this process, which ends right after.
    results.put(("ok", index, pickle.dumps(out)))


def _run_groups(groups, cfg, seeds, progress: bool, steps: int, label: str, state_paths=None,
                resume: bool = False) -> list[list[dict]]:
    """One spawned process per group; the parent draws one bar for all. A worker that dies
    or fails ends the study within a second with its agents and its error named, and the
    other workers are stopped: nothing hangs, nothing is left running. A stop asked of
    this process (:func:`request_stop`, by SIGINT) is passed to every worker, which writes
    its checkpoint and ends; then :class:`StudyInterrupted` is raised."""
    import multiprocessing as mp
    import os
    import queue
    import signal

    ctx = mp.get_context("spawn")
    updates, results = ctx.Queue(), ctx.Queue()
    state_paths = state_paths or [None] * len(groups)
    # (the agents as bytes: unpickled only once the child's watchdog runs)
    procs = [ctx.Process(target=run_as_child, args=(os.getpid(), "gats_rl.study.runner:_run_group", i, pickle.dumps(g),
                                                    cfg, seeds, updates, results,
                                                    None if state_paths[i] is None else str(state_paths[i]), resume),
                         name=f"goldfish-study-{i}", daemon=True) for i, g in enumerate(groups)]
    names = [", ".join(a.name for a in g) for g in groups]
    parts: dict[int, list[dict]] = {}
    stopped: dict[int, int] = {}
    forwarded = False
    bar = tqdm(total=steps, desc=label, unit="step", disable=not progress, mininterval=1.0,
               bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]")
    try:
        for p in procs:
            p.start()
        while len(parts) + len(stopped) < len(procs):
            if _Stop.asked and not forwarded:
                forwarded = True
                for p in procs:
                    if p.is_alive():
                        os.kill(p.pid, signal.SIGINT)
            try:
                while True:  # steps per seed, averaged over the groups running side by side
                    bar.update(updates.get_nowait() / len(procs))
            except queue.Empty:
                pass
            try:
                kind, i, payload = results.get(timeout=0.5)
            except queue.Empty:
                dead = [i for i, p in enumerate(procs) if i not in parts and i not in stopped and p.exitcode is not None]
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
            if kind == "interrupted":
                stopped[i] = payload
            else:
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
    if stopped or _Stop.asked:
        # (a group that had finished keeps its final checkpoint)
        raise StudyInterrupted(min(stopped.values(), default=steps), all(p is not None for p in state_paths))
    return [parts[i] for i in range(len(procs))]


def run_study(cfg: dict, out_dir: str | Path, *, progress: bool = True, resume: bool = False) -> dict:
    """Runs every agent of ``cfg["study"]["agents"]`` over ``cfg["study"]["seeds"]`` seeds and writes
    ``returns.csv`` (every episode), ``errors.csv``, and :func:`report_study`'s table,
    figures and summary under ``out_dir``.

    ``resume``: continue the study in ``out_dir`` (``cfg`` its own, but for
    :data:`RESUMABLE_CHANGES`) from its groups' checkpoints. A new study refuses a used
    folder. On SIGINT every group writes its checkpoint, and :class:`StudyInterrupted` is
    raised."""
    validate_config(cfg)
    progress = progress and bool((cfg.get("logger") or {}).get("progress", True))  # logger.progress: false silences the bar
    scfg = cfg["study"]
    # Every setting checked before any process starts or any file is written.
    agents = parse_agents(scfg["agents"])
    engine = check_study(agents, cfg)
    seeds = list(range(int(cfg.get("seed", 0)), int(cfg.get("seed", 0)) + int(scfg["seeds"])))
    groups = split_agents(agents, int(scfg.get("workers", 1)), engine)
    if len(groups) == 1:  # one batch in the config's order (member m is agent m // seeds), as it
        groups = [list(agents)]  # always ran: its checkpoint and its resume see the same order
    run = RunFolder(out_dir, cfg, resume=resume, mutable=RESUMABLE_CHANGES)
    out = run.path
    # The table and compiled engines checkpoint each group; the tree engine (the reference) does not.
    paths = [group_checkpoint(out, i) for i in range(len(groups))] if engine != "tree" else [None] * len(groups)
    starts = []
    for group, path in zip(groups, paths):
        found = resume and path is not None and path.exists()
        starts.append(_check_group_checkpoint(path, cfg, [a.name for a in group], seeds) if found else 0)
    # First, so that a study can be re-reported (`gats-rl goldfish --report`) from its files alone.
    run.write_config()
    if run.state is None:  # (what --resume checks the settings against)
        run.save({"config": cfg, "kind": "goldfish_study"})
    if resume:
        for group, start in zip(groups, starts):
            what = "finished" if start >= int(scfg["steps"]) else (f"resumed at step {start:,}" if start else
                                                                    "started again (no checkpoint)")
            print(f"gats-rl goldfish: {', '.join(a.name for a in group)}: {what}", flush=True)
    t0 = time.perf_counter()
    steps = int(scfg["steps"])
    by_name = {}
    # Finished groups: their results straight from their checkpoints, in this process.
    for group, path, start in zip(groups, paths, starts):
        if start >= steps:
            for r in run_agents(group, cfg, seeds, progress=False, resume=load_checkpoint(path, mmap=True)):
                by_name[r["agent"]] = r
    todo = [i for i, start in enumerate(starts) if start < steps]
    with stop_on_sigint(_Stop):  # (the flag the table engine reads at every step's end)
        if len(groups) == 1 and todo:
            # All agents in one batch: one search per step serves every depth.
            kwargs = {}
            if paths[0] is not None:
                kwargs["checkpoint"] = _group_checkpoint_writer(paths[0], cfg, [a.name for a in groups[0]], seeds)
                if starts[0]:
                    kwargs["resume"] = load_checkpoint(paths[0], mmap=True)
            by_name.update((r["agent"], r) for r in run_agents(groups[0], cfg, seeds, progress=progress, **kwargs))
        elif todo:
            # One process per group (each a batch of its agents), one thread each: the
            # machine's cores run groups side by side.
            parts = _run_groups([groups[i] for i in todo], cfg, seeds, progress, steps,
                                f"{len(agents)} agents x {len(seeds)} seeds", [paths[i] for i in todo], resume)
            by_name.update((r["agent"], r) for part in parts for r in part)
    results = [by_name[a.name] for a in agents]
    wall = time.perf_counter() - t0
    if any(starts):  # the whole run's time: before the resume too
        wall = max(r["wall_s"] for r in results)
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
