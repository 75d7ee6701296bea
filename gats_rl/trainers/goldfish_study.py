"""The paper's Goldfish study: GATS with the true model at several depths, with and
without Dyna-Q, several seeds each, trained side by side.

Each agent (a depth, Dyna-Q or not) runs all its seeds as one batched ensemble: the
``K`` seeds' Q networks are a :class:`~gats_rl.models.ensemble.StackedEnsemble`,
their fish are one ``GoldfishEnv`` of batch ``[K]``, one tree search plans for all of
them (the model env carries each node's ``"member"``, and transpositions merge on
``(member, position)``), and one SGD step updates all members, each on its own batch
from its own replay memory. This loop does not go through a TorchRL ``Collector``:
at one fish per seed a collector's per-batch overhead would be most of a step.

Logged per agent: every episode's return per seed, and every ``eval_every`` steps
the worst-case error ``e_Q = max |Q - Q*|`` over non-terminal cells and actions
(``Q*`` from value iteration), the planner's measured error
``max |Xi - Q*|`` and Proposition 1's bound ``gamma^H e_Q`` (``e_T = e_R = 0``
with the true model).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from gats_rl.data.ensemble_replay import EnsembleReplay
from gats_rl.envs import GoldfishEnv, GoldfishLayout, TrueModelEnv
from gats_rl.envs.factory import goldfish_layout
from gats_rl.models.ensemble import EnsembleQValues, StackedEnsemble
from gats_rl.planners import TreeSearchPolicy, tree_search
from gats_rl.planners.dyna import DynaQStage, make_dyna_strategy
from gats_rl.schema import validate_config
from gats_rl.value.ensemble import EnsembleDQN

__all__ = ["StudyAgent", "run_agent", "run_agents", "run_study", "parse_agents"]


@dataclass(frozen=True)
class StudyAgent:
    name: str
    depth: int
    dyna: bool = False


def parse_agents(specs) -> list[StudyAgent]:
    """``["dqn", "gats-1", "gats-2+dyna", ...]`` or dicts ``{name, depth, dyna}``."""
    out = []
    for spec in specs:
        if isinstance(spec, dict):
            out.append(StudyAgent(spec["name"], int(spec["depth"]), bool(spec.get("dyna", False))))
            continue
        text = str(spec).lower()
        dyna = text.endswith("+dyna")
        core = text.removesuffix("+dyna")
        if core == "dqn":
            depth = 0
        elif core.startswith("gats-") and core[5:].isdigit():
            depth = int(core[5:])
        else:
            raise ValueError(f"unknown agent {spec!r}: use 'dqn', 'gats-<depth>' or 'gats-<depth>+dyna'")
        if dyna and depth == 0:
            raise ValueError(f"agent {spec!r}: Dyna-Q needs a tree (depth >= 1)")
        name = "DQN" if depth == 0 else f"GATS-{depth}" + ("+Dyna" if dyna else "")
        out.append(StudyAgent(name, depth, dyna))
    return out


def _make_layout(cfg: dict) -> GoldfishLayout:
    return goldfish_layout(cfg["env"]["goldfish"], cfg["loss"]["gamma"])


def _all_cells(layout: GoldfishLayout):
    xs, ys = torch.meshgrid(torch.arange(layout.width), torch.arange(layout.height), indexing="ij")
    pos = torch.stack([xs, ys], -1).reshape(-1, 2)
    grid = layout.terminal_grid()
    live = grid[pos[:, 0], pos[:, 1]] == 0
    return pos[live]


def run_agent(agent: StudyAgent, cfg: dict, seeds, *, progress: bool = True) -> dict:
    """Trains one agent for all ``seeds`` at once; returns its logs."""
    return run_agents([agent], cfg, seeds, progress=progress)[0]


def run_agents(agents: list[StudyAgent], cfg: dict, seeds, *, progress: bool = True,
               progress_queue=None) -> list[dict]:
    """Trains every agent for every seed in one batch of ``len(agents) * len(seeds)``
    members (member ``m`` is agent ``m // K``, seed ``seeds[m % K]``; the same seed
    gives every agent the same initial Q). One tree search per step plans for all
    members, each to its own agent's depth; members never share data or parameters."""
    layout = _make_layout(cfg)
    K = len(seeds)
    M = len(agents) * K
    steps = int(cfg["study"]["steps"])
    gamma = float(cfg["loss"]["gamma"])
    base_seed = int(seeds[0])
    torch.manual_seed(base_seed * 7919 + 1)
    gen = torch.Generator().manual_seed(base_seed + 17)
    net_cfg = cfg["network"]

    def make_member():
        layers, width = [], 2
        for h in net_cfg["num_cells"]:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, 4))

    ensemble = StackedEnsemble(make_member, [int(seeds[m % K]) for m in range(M)])
    learner = EnsembleDQN(ensemble, gamma=gamma, lr=float(cfg["optim"]["lr"]), momentum=float(cfg["optim"]["momentum"]),
                          optim=cfg["optim"].get("name", "sgd"))
    env = GoldfishEnv(layout, batch_size=[M])
    model_env = TrueModelEnv.from_goldfish(layout, ensemble_members=M)
    depth = torch.tensor([agents[m // K].depth for m in range(M)])
    dyna_member = torch.tensor([agents[m // K].dyna for m in range(M)])
    any_dyna = bool(dyna_member.any())
    planner = TreeSearchPolicy(model_env, EnsembleQValues(ensemble), depth=depth, gamma=gamma,
                               transposition_key=["member", "position"], return_tree=any_dyna, max_tree_bytes=2**30)
    dcfg = cfg.get("dyna") or {}
    strategy = None
    example = TensorDict({
        "observation": torch.zeros(1, 2), "action": torch.zeros(1, dtype=torch.long),
        ("next", "observation"): torch.zeros(1, 2), ("next", "reward"): torch.zeros(1, 1),
        ("next", "terminated"): torch.zeros(1, 1, dtype=torch.bool),
    }, [1])
    if any_dyna:
        keys = [*example.keys(True, True), "member"]
        kwargs = {"keys": keys, "generator": gen}
        name = dcfg.get("strategy", "leaves")
        if name in ("leaves", "random"):
            # `dyna.num` transitions per decision and member (seed), each from its own tree.
            num = dcfg.get("num")
            kwargs["num"] = None if num is None and name == "leaves" else int(num or 4)
            kwargs["group_key"] = "member"
        elif name == "geometric":  # draws depths over the whole tree: num x members in all
            kwargs["num"] = int(dcfg.get("num") or 4) * M
        strategy = make_dyna_strategy(name, **kwargs)

    member = torch.arange(M).unsqueeze(-1)
    td = env.reset()
    td["member"] = member.clone()
    replay = EnsembleReplay(M, int(cfg["buffer"]["size"]), example, gen)
    policy = planner
    if strategy is not None:
        def store_generated(picked):
            # Only the Dyna agents' members learn from generated transitions.
            owner = picked["member"].reshape(-1)
            mine = dyna_member[owner]
            replay.add(owner[mine], picked[mine].select(*example.keys(True, True)))

        policy = TensorDictSequential(planner, DynaQStage(strategy, store_generated, value_module=planner.value_module))
    eps = float(cfg["exploration"]["eps"])
    cells = _all_cells(layout)
    q_star = layout.q_star(gamma)
    q_star_cells = q_star[cells[:, 0], cells[:, 1]]  # [C, 4]

    episodes = [[] for _ in range(M)]  # (step, return)
    running = torch.zeros(M)
    errors = []  # (step, e_Q per member, planner error per member)
    ucfg = cfg["updates"]
    learning_starts, update_every = int(ucfg["learning_starts"]), int(ucfg["update_every"])
    target_every, eval_every = int(ucfg["target_update_steps"]), int(cfg["study"].get("eval_every", 0) or 0)
    batch_size = int(cfg["buffer"]["batch_size"])
    names = ", ".join(a.name for a in agents)
    bar = tqdm(total=steps, desc=names if len(agents) == 1 else f"{len(agents)} agents x {K} seeds", unit="step",
               disable=not progress, mininterval=1.0)

    def measure(step):
        with torch.no_grad():
            n = cells.shape[0]
            obs = cells.float() / env._scale
            q = ensemble.all_members(obs)  # [M, C, 4]
            e_q = (q - q_star_cells).abs().amax((-1, -2))
            roots = TensorDict({"observation": obs.repeat(M, 1), "position": cells.repeat(M, 1),
                                "member": torch.arange(M).repeat_interleave(n).unsqueeze(-1)}, [M * n])
            xi = tree_search(roots, model_env, EnsembleQValues(ensemble), depth=depth.repeat_interleave(n),
                             gamma=gamma, transposition_key=["member", "position"], max_tree_bytes=2**30).values
            e_plan = (xi.reshape(M, n, 4) - q_star_cells).abs().amax((-1, -2))
        errors.append((step, e_q.tolist(), e_plan.tolist()))

    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        with torch.no_grad():
            policy(td)
        explore = torch.rand(M, generator=gen) < eps
        td["action"] = torch.where(explore, torch.randint(4, (M,), generator=gen), td["action"])
        td = env.step(td)
        nxt = td["next"]
        replay.add(member.squeeze(-1), TensorDict({
            "observation": td["observation"], "action": td["action"],
            ("next", "observation"): nxt["observation"], ("next", "reward"): nxt["reward"],
            ("next", "terminated"): nxt["terminated"]}, [M]))
        running += nxt["reward"].squeeze(-1)
        done = nxt["done"].squeeze(-1)
        if done.any():
            for k in done.nonzero().squeeze(-1).tolist():
                episodes[k].append((step, float(running[k])))
            running[done] = 0.0
        td = step_mdp(td, keep_other=True)
        if done.any():
            td["_reset"] = done.unsqueeze(-1)
            td.update(env.reset(td).exclude("_reset"))
            td = td.exclude("_reset")
        td["member"] = member.clone()
        if step >= learning_starts and step % update_every == 0:
            learner.update(replay.sample(batch_size))
        if step % target_every == 0:
            learner.sync_target()
        if eval_every and (step % eval_every == 0 or step == steps):
            measure(step)
        if step % 1000 == 0:
            bar.update(1000)
            if progress_queue is not None:  # the parent process draws one bar for all groups
                progress_queue.put(1000)
    bar.close()
    wall = time.perf_counter() - t0
    params = ensemble.params.detach().clone()
    out = []
    for i, agent in enumerate(agents):
        sl = slice(i * K, (i + 1) * K)
        out.append({
            "agent": agent.name, "depth": agent.depth, "dyna": agent.dyna, "seeds": list(map(int, seeds)),
            "episodes": episodes[sl], "errors": [(st, eq[sl], ep[sl]) for st, eq, ep in errors],
            # Agents trained together share the wall time; it is reported per batch.
            "wall_s": wall, "params": params[sl],
        })
    return out


# --------------------------------------------------------------------------- outputs
def _smooth(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(x) < w:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    head = c[1:w] / np.arange(1, w)
    return np.concatenate([head, (c[w:] - c[:-w]) / w])


def summarize(results: list[dict], frac: float = 0.1) -> list[dict]:
    """Per agent: mean return over the first and last ``frac`` of each seed's episodes
    (mean over seeds, with a 95% half-width over seeds), episodes per seed, wall time."""
    rows = []
    for res in results:
        firsts, lasts, counts = [], [], []
        for eps in res["episodes"]:
            rets = np.array([r for _, r in eps], dtype=float)
            counts.append(len(rets))
            if len(rets) == 0:
                continue
            k = max(1, int(math.ceil(frac * len(rets))))
            firsts.append(rets[:k].mean())
            lasts.append(rets[-k:].mean())
        n = max(1, len(firsts))

        def ci(v):
            return float(1.96 * np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")

        final_err = res["errors"][-1] if res["errors"] else None
        rows.append({
            "agent": res["agent"], "depth": res["depth"], "dyna": res["dyna"], "seeds": n,
            "first_10pct": float(np.mean(firsts)) if firsts else float("nan"), "first_10pct_ci95": ci(firsts),
            "last_10pct": float(np.mean(lasts)) if lasts else float("nan"), "last_10pct_ci95": ci(lasts),
            "episodes_per_seed": float(np.mean(counts)),
            "final_e_q": float(np.mean(final_err[1])) if final_err else float("nan"),
            "final_planner_error": float(np.mean(final_err[2])) if final_err else float("nan"),
            "wall_s": res["wall_s"],
        })
    return rows


def plot_curves(results: list[dict], path: Path, smooth: int = 50, title: str = "", steps: int | None = None) -> None:
    """Return curves against env steps: each seed's moving mean over ``smooth`` episodes,
    read at the step each episode ends and held until the next, averaged over seeds
    with a 95% band (seeds finish different numbers of episodes, so episodes do not
    line up across seeds; steps do)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8))
    last = steps or max((eps[-1][0] for res in results for eps in res["episodes"] if eps), default=1)
    grid = np.linspace(0, last, 400)
    for res in results:
        curves = []
        for eps in res["episodes"]:
            if not eps:
                continue
            ends = np.array([st for st, _ in eps], dtype=float)
            sm = _smooth(np.array([r for _, r in eps], dtype=float), smooth)
            idx = np.searchsorted(ends, grid, side="right") - 1
            curves.append(np.where(idx >= 0, sm[np.clip(idx, 0, None)], np.nan))
        if not curves:
            continue
        arr = np.stack(curves)
        # Before a seed's first episode ends its curve is undefined (NaN): average what exists.
        n = np.sum(~np.isnan(arr), 0)
        filled = np.where(np.isnan(arr), 0.0, arr)
        mean = np.where(n > 0, filled.sum(0) / np.maximum(n, 1), np.nan)
        dev = np.where(np.isnan(arr), 0.0, arr - mean) ** 2
        std = np.sqrt(dev.sum(0) / np.maximum(n - 1, 1))
        half = np.where(n > 1, 1.96 * std / np.sqrt(np.maximum(n, 1)), 0.0)
        style = "--" if res["dyna"] else "-"
        (line,) = ax.plot(grid, mean, style, lw=1.6, label=f"{res['agent']} ({len(arr)} seeds)")
        ax.fill_between(grid, mean - half, mean + half, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel(f"episode return (moving mean of {smooth} episodes)")
    ax.set_title(title or "Goldfish and gold bucket: GATS with the true model (mean, 95% band over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_errors(results: list[dict], gamma: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8))
    for res in results:
        if not res["errors"]:
            continue
        steps = np.array([e[0] for e in res["errors"]])
        e_q = np.array([np.mean(e[1]) for e in res["errors"]])
        e_plan = np.array([np.mean(e[2]) for e in res["errors"]])
        (line,) = ax.plot(steps, e_plan, "-", lw=1.6, label=f"{res['agent']}: measured max|Xi - Q*|")
        ax.plot(steps, gamma ** res["depth"] * e_q, ":", color=line.get_color(), lw=1.6,
                label=f"{res['agent']}: bound gamma^H e_Q")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("worst-case error (mean over seeds)")
    ax.set_yscale("log")
    ax.set_title("Proposition 1 with the true model (e_T = e_R = 0): bound vs measured planner error")
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_table(rows: list[dict], path: Path) -> str:
    lines = ["| agent | mean return, first 10% of episodes | last 10% | episodes / seed | final e_Q | final max abs(Xi - Q*) | wall time |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['agent']} | {r['first_10pct']:.3f} ± {r['first_10pct_ci95']:.3f} | {r['last_10pct']:.3f} ± "
            f"{r['last_10pct_ci95']:.3f} | {r['episodes_per_seed']:.0f} | {r['final_e_q']:.3f} | "
            f"{r['final_planner_error']:.3f} | {r['wall_s']:.0f} s |")
    text = "\n".join(lines) + "\n\n(± is the 95% half-width over seeds.)\n"
    path.write_text(text)
    return text


def _split_agents(agents: list[StudyAgent], workers: int) -> list[list[StudyAgent]]:
    """Groups for ``workers`` processes: the deepest agent alone sets a group's levels
    per step, so agents go, deepest first, to the group with the fewest levels so far."""
    workers = max(1, min(workers, len(agents)))
    groups = [[] for _ in range(workers)]
    cost = [0.0] * workers
    for agent in sorted(agents, key=lambda a: -a.depth):
        i = min(range(workers), key=lambda j: cost[j])
        groups[i].append(agent)
        # levels dominate a step; every member adds a little
        cost[i] = max(cost[i], agent.depth + 1) + 0.5
    return [g for g in groups if g]


def _run_group(agents, cfg, seeds, progress_queue=None):
    torch.set_num_threads(1)
    return run_agents(agents, cfg, seeds, progress=False, progress_queue=progress_queue)


def run_study(cfg: dict, out_dir: str | Path, *, progress: bool = True) -> dict:
    """Runs every agent of ``cfg["study"]["agents"]`` over ``cfg["study"]["seeds"]`` seeds and writes
    ``returns.csv``, ``errors.csv``, ``returns.png``, ``errors.png``, ``table.md`` and
    ``summary.json`` under ``out_dir``."""
    validate_config(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scfg = cfg["study"]
    agents = parse_agents(scfg["agents"])
    seeds = list(range(int(cfg.get("seed", 0)), int(cfg.get("seed", 0)) + int(scfg["seeds"])))
    t0 = time.perf_counter()
    groups = _split_agents(agents, int(scfg.get("workers", 1)))
    if len(groups) == 1:
        # All agents in one batch: one tree search per step serves every depth.
        results = run_agents(agents, cfg, seeds, progress=progress)
    else:
        # One process per group (each a batch of its agents), one thread each: the
        # machine's cores run groups side by side.
        import multiprocessing as mp
        import queue

        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ctx.Pool(len(groups)) as pool:
            updates = manager.Queue()
            jobs = [pool.apply_async(_run_group, (g, cfg, seeds, updates)) for g in groups]
            # Steps per seed, averaged over the groups running side by side.
            bar = tqdm(total=int(scfg["steps"]), desc=f"{len(agents)} agents x {len(seeds)} seeds",
                       unit="step", disable=not progress, mininterval=1.0,
                       bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]")
            while not all(j.ready() for j in jobs):
                try:
                    bar.update(updates.get(timeout=0.5) / len(groups))
                except queue.Empty:
                    pass
            bar.close()
            parts = [j.get() for j in jobs]
        by_name = {r["agent"]: r for part in parts for r in part}
        results = [by_name[a.name] for a in agents]
    wall = time.perf_counter() - t0
    with open(out / "returns.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "seed", "episode", "step", "return"])
        for res in results:
            for seed, eps in zip(res["seeds"], res["episodes"]):
                for i, (step, ret) in enumerate(eps):
                    w.writerow([res["agent"], seed, i + 1, step, f"{ret:.6g}"])
    with open(out / "errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "seed", "step", "e_q", "planner_error", "bound"])
        for res in results:
            for step, e_q, e_plan in res["errors"]:
                for seed, a, b in zip(res["seeds"], e_q, e_plan):
                    w.writerow([res["agent"], seed, step, f"{a:.6g}", f"{b:.6g}", f"{cfg['loss']['gamma'] ** res['depth'] * a:.6g}"])
    rows = summarize(results)
    plot_curves(results, out / "returns.png", smooth=int(scfg.get("smooth", 50)), steps=int(scfg["steps"]))
    plot_errors(results, float(cfg["loss"]["gamma"]), out / "errors.png")
    table = write_table(rows, out / "table.md")
    summary = {"wall_s": wall, "agents": rows, "config": copy.deepcopy(cfg)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return {"summary": summary, "results": results, "table": table, "out_dir": str(out)}
