"""What a finished Goldfish study's agents kept in their replay memories (issue 27: why GATS's
Q diverges on true transitions and DQN's does not).

Reads a study folder's final group checkpoints (the table engine's compact memories: one
``state * A + action`` per stored step) and prints, per agent (mean over seeds, min-max):
the share of stored transitions that are self-loops (a move into a wall: the next state is
the state), the share on the agent's most-stored cell, the cells and (cell, action) pairs
ever stored, the share that end an episode, and the final e_Q (``errors.csv``).

Then what the members' TD targets bootstrap from, read with the checkpoint's Q, target net
and the member's own planner (the engine's plan, at the checkpoint's step). A stored
transition ``(s, a, s')`` not ending an episode is learnt towards ``r + gamma * Q_target(s', b)``
with ``b = argmax_a' Q_target(s', a')`` (DQN) or ``argmax_a' Q(s', a')`` (``loss.double_dqn``);
its *bootstrap pair* is ``(s', b)``. Per agent:

- ``off-plan``: the share of stored targets whose bootstrap action is not what the member's
  planner does at ``s'`` (the planner's first best action; a run with ``study.form.tie_break:
  random`` breaks exact ties otherwise). Full-tree planners only: UCT members are refused;
- ``rare``: the share whose bootstrap pair is itself stored fewer than ``--rare`` times the
  memory's size (default 1e-4): a value the data barely corrects;
- ``Q - Q* bootstrapped``: the mean signed error of the target net's value of the bootstrap
  pairs, over the stored targets, against ``Q - Q* stored``: the online Q's over the stored
  pairs themselves.

    python tools/goldfish_replay_stats.py docs/results/goldfish_ablation/ours

A run with the notebook's replay (``study.form.replay: notebook``) keeps its memory in
another form and is refused.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gats_rl.checkpoint import load_checkpoint  # noqa: E402
from gats_rl.config import load_config  # noqa: E402
from gats_rl.envs import TrueModelEnv  # noqa: E402
from gats_rl.envs.factory import goldfish_env  # noqa: E402
from gats_rl.study.agents import parse_agents  # noqa: E402
from gats_rl.study.engines import _Setup, study_form  # noqa: E402
from gats_rl.study.tabular import (  # noqa: E402
    EnumeratedModel,
    LevelTables,
    PlannerForm,
    form_search,
    table_search,
)


def member_tables(cfg: dict, state: dict, model: EnumeratedModel, obs_table: torch.Tensor):
    """The group's ``Q [M, S, A]``, its target net's ``[M, S, A]`` and its planners'
    ``Xi [M, S, A]`` at the checkpoint's step, as the table engine's ``plan()`` computes them
    (the members rebuilt by the engine's own setup, then the checkpoint's state loaded)."""
    names = {a.name: a for a in parse_agents(cfg["study"]["agents"])}
    agents = [names[n] for n in state["agents"]]
    uct = [a.name for a in agents if a.simulations]
    if uct:
        raise ValueError(f"agents {uct} plan by UCT; this tool reads full-tree planners only")
    setup = _Setup(agents, cfg, list(state["seeds"]))
    setup.load_state_dict(state["setup"])
    form = study_form(cfg)
    planner_form = PlannerForm(form["planner_reward"], bool(form["planner_terminal_stop"]), form["planner_y_clamp"])
    with torch.no_grad():
        q = setup.ensemble.all_members(obs_table.to(setup.dtype))
        q_target = setup.ensemble.all_members(obs_table.to(setup.dtype), setup.learner.target)
        if planner_form.is_model:
            xi = table_search(model, q, setup.depth, setup.gamma)
        else:
            tables = LevelTables.from_layout(setup.layout, planner_form, int(setup.depth.max()))
            xi = form_search(tables, q, setup.depth, setup.gamma)
    return q.double(), q_target.double(), xi


def memory_stats(run: Path, rare: float = 1e-4) -> list[dict]:
    cfg = load_config(run / "config.yaml")
    if (cfg["study"].get("form") or {}).get("replay", "aligned") == "notebook":
        raise ValueError(f"{run}: the notebook's replay is stored in another form; this tool reads aligned memories")
    env = goldfish_env(cfg["env"]["goldfish"], float(cfg["loss"]["gamma"]))  # (its observation: what Q reads)
    layout = env.layout
    cells = layout.all_cells()
    model = EnumeratedModel.from_env(TrueModelEnv.from_goldfish(env),
                                     TensorDict({"observation": env.observation_from_position(cells).float(),
                                                 "position": cells}, [cells.shape[0]]))
    S, A = model.num_states, model.num_actions
    nxt, term = model.next_index.reshape(-1), model.terminated.reshape(-1)
    state_of = torch.arange(S * A) // A
    gamma = float(cfg["loss"]["gamma"])
    double = bool(cfg["loss"].get("double_dqn", False))
    q_star = layout.q_star(gamma)[cells[:, 0], cells[:, 1]].double().reshape(-1)  # [S * A]
    errors = {}
    with open(run / "errors.csv") as f:
        for row in csv.DictReader(f):
            errors[(row["agent"], int(row["seed"]))] = float(row["e_q"])  # (the last row per seed: the final)
    out = []
    for path in sorted((run / "checkpoints").glob("group-*.pt")):
        state = load_checkpoint(path, mmap=True)
        rep = state["replay"]
        rows, sizes = rep["rows"].long(), rep["size"].tolist()
        K = len(state["seeds"])
        q_all, target_all, xi_all = member_tables(cfg, state, model, env.observation_from_position(cells).float())
        offsets = [0]
        for n in sizes:
            offsets.append(offsets[-1] + n)
        for i, agent in enumerate(state["agents"]):
            per_seed = []
            for j, seed in enumerate(state["seeds"]):
                m = i * K + j
                r = rows[offsets[m]:offsets[m + 1]]
                cell = state_of[r]
                counts = torch.bincount(cell, minlength=S)
                q, q_target, plan = q_all[m], target_all[m], xi_all[m].argmax(-1)  # plan: the first best
                boot_action = (q if double else q_target).argmax(-1)  # [S]: the TD target's action per state
                pair_counts = torch.bincount(r, minlength=S * A)
                live = r[~term[r]]  # the stored targets that bootstrap
                s2 = nxt[live]
                boot_pair = s2 * A + boot_action[s2]
                err, target_err = q.reshape(-1) - q_star, q_target.reshape(-1) - q_star
                per_seed.append({
                    "seed": int(seed), "self_loop": float(((nxt[r] == cell) & ~term[r]).float().mean()),
                    "top_cell": float(counts.max()) / r.numel(),
                    "cells": int((counts > 0).sum()), "pairs": int(torch.unique(r).numel()),
                    "terminal": float(term[r].float().mean()), "stored": int(r.numel()),
                    "off_plan": float((boot_action[s2] != plan[s2]).float().mean()),
                    "rare": float((pair_counts[boot_pair] < rare * r.numel()).float().mean()),
                    "boot_err": float(target_err[boot_pair].mean()), "stored_err": float(err[r].mean()),
                    "e_q": errors.get((agent, seed)),
                })
            out.append({"agent": agent, "seeds": per_seed})
    return out


def table(stats: list[dict]) -> str:
    def cell(values, fmt):
        v = [x for x in values if x is not None]
        return f"{sum(v) / len(v):{fmt}} ({min(v):{fmt}}–{max(v):{fmt}})" if v else "—"

    lines = ["| agent | self-loops | on the most-stored cell | cells stored | (cell, action) pairs | "
             "episode ends | final e_Q |", "|---|---|---|---|---|---|---|"]
    for a in stats:
        s = a["seeds"]
        lines.append(f"| {a['agent']} | {cell([x['self_loop'] for x in s], '.1%')} | "
                     f"{cell([x['top_cell'] for x in s], '.1%')} | {cell([x['cells'] for x in s], '.0f')} | "
                     f"{cell([x['pairs'] for x in s], '.0f')} | {cell([x['terminal'] for x in s], '.2%')} | "
                     f"{cell([x['e_q'] for x in s], '.3g')} |")
    lines += ["", "| agent | off-plan bootstrap | rare bootstrap pair | Q − Q* bootstrapped | Q − Q* stored | "
              "final e_Q |", "|---|---|---|---|---|---|"]
    for a in stats:
        s = a["seeds"]
        lines.append(f"| {a['agent']} | {cell([x['off_plan'] for x in s], '.1%')} | "
                     f"{cell([x['rare'] for x in s], '.1%')} | {cell([x['boot_err'] for x in s], '.3g')} | "
                     f"{cell([x['stored_err'] for x in s], '.3g')} | {cell([x['e_q'] for x in s], '.3g')} |")
    return "\n".join(lines)


def seed_table(stats: list[dict]) -> str:
    """One row per agent and seed: the bootstrap columns beside e_Q (whether they predict it)."""
    lines = ["| agent | seed | self-loops | episode ends | off-plan bootstrap | rare bootstrap pair | "
             "Q − Q* bootstrapped | Q − Q* stored | e_Q |", "|---|---|---|---|---|---|---|---|---|"]
    for a in stats:
        for x in a["seeds"]:
            e_q = "—" if x["e_q"] is None else f"{x['e_q']:.3g}"
            lines.append(f"| {a['agent']} | {x['seed']} | {x['self_loop']:.1%} | {x['terminal']:.2%} | {x['off_plan']:.1%} | "
                         f"{x['rare']:.1%} | "
                         f"{x['boot_err']:.3g} | {x['stored_err']:.3g} | {e_q} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--rare", type=float, default=1e-4,
                    help="a bootstrap pair stored fewer than this share of the memory counts as rare")
    ap.add_argument("--per-seed", action="store_true", help="also one row per seed")
    args = ap.parse_args(argv)
    for run in args.runs:
        stats = memory_stats(run, args.rare)
        print(f"{run.name}:\n{table(stats)}\n")
        if args.per_seed:
            print(seed_table(stats) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
