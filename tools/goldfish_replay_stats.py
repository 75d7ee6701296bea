"""What a finished Goldfish study's agents kept in their replay memories (issue 27: why GATS's
Q diverges on true transitions and DQN's does not).

Reads a study folder's final group checkpoints (the table engine's compact memories: one
``state * A + action`` per stored step) and prints, per agent (mean over seeds, min-max):
the share of stored transitions that are self-loops (a move into a wall: the next state is
the state), the share on the agent's most-stored cell, the cells and (cell, action) pairs
ever stored, the share that end an episode, and the final e_Q (``errors.csv``).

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
from gats_rl.envs import GoldfishEnv, TrueModelEnv  # noqa: E402
from gats_rl.envs.factory import goldfish_layout  # noqa: E402
from gats_rl.study.tabular import EnumeratedModel  # noqa: E402


def memory_stats(run: Path) -> list[dict]:
    cfg = load_config(run / "config.yaml")
    if (cfg["study"].get("form") or {}).get("replay", "aligned") == "notebook":
        raise ValueError(f"{run}: the notebook's replay is stored in another form; this tool reads aligned memories")
    layout = goldfish_layout(cfg["env"]["goldfish"], float(cfg["loss"]["gamma"]))
    env = GoldfishEnv(layout)
    cells = layout.all_cells()
    model = EnumeratedModel.from_env(TrueModelEnv.from_goldfish(env),
                                     TensorDict({"observation": env.observation_from_position(cells).float(),
                                                 "position": cells}, [cells.shape[0]]))
    S, A = model.num_states, model.num_actions
    nxt, term = model.next_index.reshape(-1), model.terminated.reshape(-1)
    state_of = torch.arange(S * A) // A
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
                per_seed.append({
                    "self_loop": float(((nxt[r] == cell) & ~term[r]).float().mean()),
                    "top_cell": float(counts.max()) / r.numel(),
                    "cells": int((counts > 0).sum()), "pairs": int(torch.unique(r).numel()),
                    "terminal": float(term[r].float().mean()), "stored": int(r.numel()),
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
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    args = ap.parse_args(argv)
    for run in args.runs:
        print(f"{run.name}:\n{table(memory_stats(run))}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
