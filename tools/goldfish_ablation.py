"""The Goldfish ablation of issue 27: one difference between the study's form and the
authors' notebook's at a time, in both directions, for DQN, GATS-2 and GATS-10.

    python tools/goldfish_ablation.py list                       # the runs and their overrides
    python tools/goldfish_ablation.py run NAME [--steps N] [--out DIR]   # one run (a killed one resumes)
    python tools/goldfish_ablation.py run all  [--steps N] [--out DIR]   # every run not done yet
    python tools/goldfish_ablation.py run NAME --set study.workers=1    # extra overrides for every run
    python tools/goldfish_ablation.py table [--out DIR]          # the table of which difference moves which claim

A run is ``gats-rl goldfish`` on ``goldfish_study`` ("ours") or ``goldfish_study_notebook``
("notebook") with one difference switched; its folder is ``DIR/NAME`` (default
``runs/goldfish_ablation``). Runs whose ``summary.json`` exists are skipped by ``run all``.
The table reads each run's ``summary.json``: per agent the last-10% return, the
first-100k-steps return, the final e_Q, and the claims (GATS-10 best at the end; GATS-2
above DQN over the first 100k steps and below it at the end; GATS worsens Q).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

AGENTS = "study.agents=[dqn, gats-2, gats-10]"
#: Every run on the table engine: one engine for every difference (the compiled engine runs
#: the study's own form only, so `auto` would put the two sides of a difference on two engines).
ENGINE = "study.engine=table"

#: difference -> (ours, the notebook's): the overrides that set it.
DIFFERENCES = {
    "loss_reduction": ("study.form.loss_reduction=mean", "study.form.loss_reduction=sum"),
    "replay": ("study.form.replay=aligned", "study.form.replay=notebook"),
    "target_init": ("study.form.target_init=copy", "study.form.target_init=independent"),
    "planner_reward": ("study.form.planner_reward=model", "study.form.planner_reward=after_move"),
    "planner_terminal_stop": ("study.form.planner_terminal_stop=true", "study.form.planner_terminal_stop=false"),
    "planner_y_clamp": ("study.form.planner_y_clamp=grid", "study.form.planner_y_clamp=remaining_depth"),
    "action_order": ("env.goldfish.action_order=[up,down,left,right]", "env.goldfish.action_order=[up,left,down,right]"),
    "reward_on": ("env.goldfish.reward_on=arrival", "env.goldfish.reward_on=departure"),
}


def runs() -> dict[str, tuple[str, list[str]]]:
    """name -> (preset, overrides)."""
    out = {"ours": ("goldfish_study", [AGENTS, ENGINE]), "notebook": ("goldfish_study_notebook", [AGENTS, ENGINE])}
    for key, (ours, theirs) in DIFFERENCES.items():
        out[f"notebook-but-ours-{key}"] = ("goldfish_study_notebook", [AGENTS, ENGINE, ours])
        out[f"ours-but-notebook-{key}"] = ("goldfish_study", [AGENTS, ENGINE, theirs])
    return out


def run_one(name: str, out: Path, steps: int | None, extra: list[str] = ()) -> None:
    preset, overrides = runs()[name]
    overrides = [*overrides, *extra]
    folder = out / name
    if (folder / "summary.json").exists():
        print(f"{name}: done already ({folder})")
        return
    if (folder / "config.yaml").exists():  # a killed run: on from its checkpoints, with its own settings
        cmd = ["gats-rl", "goldfish", "--resume", str(folder)]
    else:
        cmd = ["gats-rl", "goldfish", "--preset", preset, "--out", str(folder), *overrides]
        if steps:
            cmd += ["--steps", str(steps)]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def table(out: Path) -> str:
    lines = ["| run | agent | first 100k steps | last 10% | last 10%: bucket / shark / timeout | final e_Q |",
             "|---|---|---|---|---|---|"]
    claims = ["", "| run | GATS-10 best at the end | GATS-2 above DQN early | GATS-2 below DQN at the end | "
              "GATS-10's e_Q above DQN's |", "|---|---|---|---|---|"]
    for name in runs():
        path = out / name / "summary.json"
        if not path.exists():
            continue
        agents = {a["agent"]: a for a in json.loads(path.read_text())["agents"]}
        for agent in ("DQN", "GATS-2", "GATS-10"):
            a = agents.get(agent)
            if a is None:
                continue
            share = " / ".join(f"{a.get(f'last_10pct_{k}', float('nan')):.0%}" for k in ("bucket", "shark", "timeout"))
            lines.append(f"| {name} | {agent} | {a['early']:.3f} | {a['last_10pct']:.3f} | {share} "
                         f"| {a.get('final_e_q', float('nan')):.3g} |")
        if {"DQN", "GATS-2", "GATS-10"} <= set(agents):
            last = {k: agents[k]["last_10pct"] for k in agents}
            early = {k: agents[k]["early"] for k in agents}
            e_q = {k: agents[k].get("final_e_q", float("nan")) for k in agents}
            yes = {True: "yes", False: "no"}
            claims.append(f"| {name} | {yes[last['GATS-10'] == max(last.values())]} | {yes[early['GATS-2'] > early['DQN']]} "
                          f"| {yes[last['GATS-2'] < last['DQN']]} | {yes[e_q['GATS-10'] > e_q['DQN']]} |")
    return "\n".join(lines + claims)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=["list", "run", "table"])
    ap.add_argument("name", nargs="?", default=None)
    ap.add_argument("--steps", type=int, default=None, help="env steps per seed (default: the preset's 2.1M)")
    ap.add_argument("--out", default="runs/goldfish_ablation")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an extra override for every run (e.g. study.workers=1: one process, the other core free)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.command == "list":
        for name, (preset, overrides) in runs().items():
            print(f"{name:<40} {preset:<24} {' '.join(overrides[1:])}")
        return 0
    if args.command == "run":
        names = list(runs()) if args.name == "all" else [args.name]
        unknown = [n for n in names if n not in runs()]
        if unknown or not names or names == [None]:
            print(f"unknown run {args.name!r}; known: all, {', '.join(runs())}", file=sys.stderr)
            return 2
        for name in names:
            run_one(name, out, args.steps, args.set)
        return 0
    print(table(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
