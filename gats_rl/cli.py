"""The ``gats-rl`` command.

Examples::

    gats-rl dqn                                   # DQN on Goldfish (preset dqn_goldfish)
    gats-rl dqn --preset dqn_pong collector.total_frames=100000
    gats-rl dqn --resume runs/dqn_pong-20261212-101500
    gats-rl gats --env goldfish --depth 2         # GATS with the true model (preset gats_goldfish)
    gats-rl goldfish                              # the quick Goldfish study (--full: the whole study)
    gats-rl presets                               # list the YAML presets
    gats-rl atari-info Pong                       # modes, difficulties, actions of a game
    gats-rl collect --game Pong --frames 100000 --out data/pong_train          # frames for the GDM
    gats-rl gdm train --data data/pong_train --test-data data/pong_test --run-dir runs/gdm
    gats-rl gdm eval --run-dir runs/gdm --data data/pong_test --dqn runs/dqn_pong
    gats-rl gdm rollouts --run-dir runs/gdm --data data/pong_test --out rollouts.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser"]


def _add_run_args(p: argparse.ArgumentParser) -> None:
    """The arguments every training command shares (dqn, gats)."""
    p.add_argument("--run-dir", default=None, help="output folder (default: <logger.log_dir>/<exp_name>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its last checkpoint (same settings)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides: dotted.key=value, or group=option to swap a config group (world_model=pong_paper)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gats-rl",
        description="Generative Adversarial Tree Search (GATS) on TorchRL: environments, DQN baselines, "
        "the GDM + reward-predictor world model, tree-search (GATS) agents and the Goldfish study.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Settings come from YAML presets (see `gats-rl presets`); override any of them with "
        "key.sub=value arguments, e.g. `gats-rl dqn optim.lr=1e-4 seed=3`.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("dqn", help="train DQN / Double DQN", description="Train DQN / Double DQN from a preset.")
    p.add_argument("--preset", default="dqn_goldfish", help="preset name or YAML path (default: dqn_goldfish)")
    _add_run_args(p)

    p = sub.add_parser("gats", help="train GATS: DQN acting through the tree-search planner",
                       description="Train GATS (Algorithm 1): DQN / Double DQN whose actions come from a depth-H "
                       "tree search on a model env. Goldfish uses the exact model.")
    p.add_argument("--preset", default=None, help="preset name or YAML path (default: gats_<env>)")
    p.add_argument("--env", default="goldfish", help="shortcut for the preset gats_<env> (default: goldfish)")
    p.add_argument("--depth", type=int, default=None, help="tree depth H (planner.depth); 0 is plain DQN")
    _add_run_args(p)

    p = sub.add_parser("goldfish", help="the paper's Goldfish study (quick by default, --full for the whole)",
                       description="GATS with the true model on the Goldfish gridworld at several depths, with and "
                       "without Dyna-Q, several seeds each trained as one batch; writes the return curves, a table, "
                       "raw CSVs and the e_Q / Proposition 1 plot.")
    p.add_argument("--full", action="store_true", help="the full study (preset goldfish_study) instead of the quick one")
    p.add_argument("--resume", metavar="RUN", default=None,
                   help="continue the study in RUN from its groups' checkpoints (its own settings; overrides of "
                   "study.checkpoint_every and logger.progress only); a finished study's outputs are rewritten")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="redraw the table and figures of a finished study in DIR from its CSV files, without running")
    p.add_argument("--at", type=int, nargs="+", default=None, metavar="STEP",
                   help="with --report: draw the per-agent state pictures (states_<agent>.png) at these steps "
                   "(the nearest eval steps; default: the first, middle and last)")
    p.add_argument("--seed-index", type=int, default=0, help="with --report: which seed's states to draw (0 = the first)")
    p.add_argument("--preset", default=None, help="preset name or YAML path (overrides --full)")
    p.add_argument("--depths", type=int, nargs="+", default=None, help="depths of the plain agents (0 = DQN)")
    p.add_argument("--dyna-depths", type=int, nargs="*", default=None, help="depths of the GATS + Dyna-Q agents")
    p.add_argument("--seeds", type=int, default=None, help="seeds per agent")
    p.add_argument("--steps", type=int, default=None, help="env steps per seed")
    p.add_argument("--out", default=None, help="output folder (default: runs/<preset>-<time>)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides: dotted.key=value, or group=option to swap a config group (world_model=pong_paper)")

    p = sub.add_parser("collect", help="fill an on-disk replay buffer with Atari frames (for the GDM)",
                       description="Play one Atari env under a random policy or a trained DQN and store the "
                       "transitions, in time order with episode ends, as a TorchRL memmap replay buffer.")
    p.add_argument("--game", required=True, help="e.g. Pong (see `gats-rl atari-info`)")
    p.add_argument("--mode", type=int, default=None, help="ALE game mode (default: the ROM's)")
    p.add_argument("--difficulty", type=int, default=None, help="ALE difficulty (default: the ROM's)")
    p.add_argument("--frames", type=int, required=True, help="transitions (agent steps) to store")
    p.add_argument("--out", required=True, help="output folder (must be new or empty)")
    p.add_argument("--policy", default="random",
                   help="'random'; 'tracker' (Pong: follows the ball read from the frame, with --eps random "
                   "actions, default 0.1; it scores and concedes, for the reward predictor); or a `gats-rl dqn` run "
                   "dir whose checkpoint.pt acts greedily (default: random)")
    p.add_argument("--eps", type=float, default=None,
                   help="random-action probability with a DQN or tracker policy (default: the DQN's eval.eps; 0.1)")
    p.add_argument("--action-set", default=None,
                   help="minimal | reduced | full, for the random policy (default: minimal; a DQN's own)")
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("gdm", help="train / evaluate the GDM world model on collected frames",
                       description="The generative dynamics model (GDM) and reward predictor of GATS.")
    gsub = p.add_subparsers(dest="gdm_command", metavar="GDM_COMMAND")
    gsub.required = True
    g = gsub.add_parser("train", help="train GDM + RP on a collected buffer")
    g.add_argument("--data", default=None, help="training frames (a `gats-rl collect` folder); "
                   "with --resume, defaults to the run's")
    g.add_argument("--test-data", default=None, help="held-out frames for test metrics and images "
                   "(default: the training data)")
    g.add_argument("--run-dir", required=True, help="output folder")
    g.add_argument("--preset", default="gdm_pong", help="preset name or YAML path (default: gdm_pong)")
    g.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
    g.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    g.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides: dotted.key=value, or group=option to swap a config group (world_model=pong_paper)")
    g = gsub.add_parser("eval", help="k-step rollout errors, RP confusion matrix, Q deviation")
    g.add_argument("--run-dir", required=True, help="a `gats-rl gdm train` run dir")
    g.add_argument("--data", required=True, help="held-out frames (a `gats-rl collect` folder)")
    g.add_argument("--dqn", default=None, help="a `gats-rl dqn` run dir: adds |Q(x^) - Q(x)| / |Q(x)|")
    g.add_argument("--steps", type=int, default=8, help="rollout steps k (default: 8)")
    g.add_argument("--sequences", type=int, default=256, help="held-out windows (default: 256)")
    g.add_argument("--rp-transitions", type=int, default=None, help="transitions for the RP (default: all)")
    g.add_argument("--out", default=None, help="output folder (default: RUN_DIR/eval)")
    g.add_argument("--seed", type=int, default=0)
    g = gsub.add_parser("tree-error", help="the planner's tree on the GDM + RP against the real emulator "
                        "(Proposition 1 on Atari)",
                        description="Expands the depth-H tree from real states on the GDM + RP and on the real "
                        "game (AtariTrueModelEnv), with one Q at the leaves: frame and reward errors per level, "
                        "|Xi_GDM - Xi_true| and Proposition 1's model term.")
    g.add_argument("--run-dir", required=True, help="a `gats-rl gdm train` run dir")
    g.add_argument("--dqn", default=None, help="a `gats-rl dqn` run dir for the leaves' Q (default: a Nature CNN "
                   "at its seeded initialisation)")
    g.add_argument("--states", type=int, default=200, help="real root states (default: 200)")
    g.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3], help="tree depths H (default: 1 2 3)")
    g.add_argument("--gamma", type=float, default=0.99, help="discount (default: 0.99)")
    g.add_argument("--out", default=None, help="output folder (default: RUN_DIR/tree_error)")
    g.add_argument("--seed", type=int, default=1000, help="the roots' episodes and the default Q (default: 1000, "
                   "not a collection seed)")
    g = gsub.add_parser("export", help="a run's weights as a small folder to start from (eval, tree-error, transfer)",
                        description="Writes OUT/checkpoint.pt (the generator's and RP's weights, the config; no "
                        "optimiser state) and OUT/config.yaml, which gdm eval / rollouts / tree-error and the "
                        "domain-transfer example read like a run folder.")
    g.add_argument("--run-dir", required=True, help="a `gats-rl gdm train` run dir")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--with-critic", action="store_true", help="keep the critic's weights too")
    g = gsub.add_parser("rollouts", help="PNG of random action sequences unrolled from one test state")
    g.add_argument("--run-dir", required=True, help="a `gats-rl gdm train` run dir")
    g.add_argument("--data", required=True, help="held-out frames (a `gats-rl collect` folder)")
    g.add_argument("--sequences", type=int, default=8, help="action sequences = rows (default: 8)")
    g.add_argument("--length", type=int, default=5, help="actions per sequence = steps (default: 5)")
    g.add_argument("--truth", action="store_true", help="held-out windows on their own actions, each GDM row "
                   "with the true frames under it (default: random actions from one state)")
    g.add_argument("--out", required=True, help="PNG path")
    g.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("presets", help="list the YAML presets")
    p.add_argument("name", nargs="?", help="print this preset, resolved")

    p = sub.add_parser("atari-info", help="modes, difficulties and action sets of an Atari game")
    p.add_argument("game", help="e.g. Pong, CrazyClimber, ALE/Breakout-v5")
    return parser


def _cmd_dqn(args, trainer: str = "dqn") -> int:
    import yaml

    from gats_rl.config import load_config

    if args.resume:
        run_dir = Path(args.resume)
        cfg_path = run_dir / "config.yaml"
        if not cfg_path.exists():
            raise ValueError(f"--resume {run_dir}: no config.yaml there; is it a run folder?")
        cfg = load_config(cfg_path, args.overrides)
    else:
        cfg = load_config(args.preset, args.overrides)
        run_dir = args.run_dir
    if args.print_config:
        print(yaml.safe_dump(cfg, sort_keys=False))
        return 0
    from gats_rl.trainers.loop import (  # GATS, and DQN as the same loop without a planner
        default_run_dir,
        train,
    )

    run_dir = run_dir or default_run_dir(cfg)
    print(f"gats-rl {trainer}: {cfg['env']['name']}, writing to {run_dir}", flush=True)
    summary = train(cfg, run_dir, resume=bool(args.resume))
    print(json.dumps(summary, indent=2))
    print(f"returns plot: {Path(run_dir) / 'returns.png'}\nlogs: {run_dir}")
    return 0


def _cmd_gats(args) -> int:
    if args.preset is None:
        args.preset = f"gats_{args.env.lower()}"
    if args.depth is not None:
        args.overrides = [f"planner.depth={args.depth}", *args.overrides]
    return _cmd_dqn(args, trainer="gats")


def _cmd_goldfish(args) -> int:
    import yaml

    from gats_rl.config import load_config
    from gats_rl.schema import validate_config
    from gats_rl.study import parse_agents

    if args.report:
        return _report_goldfish(Path(args.report), at=args.at, seed_index=args.seed_index)
    preset = args.preset or ("goldfish_study" if args.full else "goldfish_study_quick")
    if args.resume:
        given = [f for f, v in (("--preset", args.preset), ("--full", args.full), ("--depths", args.depths),
                                ("--dyna-depths", args.dyna_depths), ("--seeds", args.seeds), ("--steps", args.steps),
                                ("--out", args.out)) if v not in (None, False)]
        if given:
            raise ValueError(f"--resume continues a study with its own settings: drop {', '.join(given)}")
        args.out = args.resume
        preset = Path(args.resume) / "config.yaml"
        if not preset.is_file():
            raise ValueError(f"--resume {args.resume}: no config.yaml there; is it a Goldfish study's folder?")
    cfg = load_config(preset, args.overrides)
    scfg = cfg["study"]
    agents = [a if isinstance(a, dict) else str(a).lower() for a in scfg["agents"]]
    for depths, dyna in ((args.depths, False), (args.dyna_depths, True)):
        if depths is None:
            continue
        bad = [d for d in depths if d < 0 or (dyna and d == 0)]
        if bad:
            raise ValueError(f"depths must be >= 0 (>= 1 with Dyna-Q), got {bad}")
        agents = [a for a, parsed in zip(agents, parse_agents(agents)) if parsed.dyna != dyna]
        agents += [("dqn" if d == 0 else f"gats-{d}") + ("+dyna" if dyna else "") for d in depths]
    parse_agents(agents)  # fail before running
    scfg["agents"] = agents
    if args.seeds is not None:
        scfg["seeds"] = args.seeds
    if args.steps is not None:
        scfg["steps"] = args.steps
    validate_config(cfg)  # the flags too (--seeds 0, --steps 0)
    if args.print_config:
        print(yaml.safe_dump(cfg, sort_keys=False))
        return 0
    import torch

    from gats_rl.study import run_study

    # Small networks: intra-op threads only add synchronisation (and thrash on a shared machine).
    torch.set_num_threads(1)
    from gats_rl.study.engines import StudyInterrupted

    out = Path(args.out or Path("runs") / f"{Path(preset).stem}-{time.strftime('%Y%m%d-%H%M%S')}")
    print(f"gats-rl goldfish: {len(agents)} agents x {scfg['seeds']} seeds x {scfg['steps']} steps -> {out}", flush=True)
    try:
        result = run_study(cfg, out, resume=bool(args.resume))
    except StudyInterrupted as stop:
        how = f"resume with: gats-rl goldfish --resume {out}" if stop.saved else "no checkpoint (study.engine: tree)"
        print(f"gats-rl goldfish: interrupted at step {stop.step:,}; {how}", file=sys.stderr)
        return 130
    print(result["console_table"])
    print(f"wall time: {result['summary']['wall_s']:.0f} s")
    _print_goldfish_files(out)
    return 0


def _print_goldfish_files(out: Path) -> None:
    print(f"figure: {out / 'returns.png'}\noutcomes: {out / 'outcomes.png'}\nerrors vs Proposition 1: "
          f"{out / 'errors.png'}\ntable (every column): {out / 'table.md'}\nevery episode: {out / 'returns.csv'}")
    if (out / "deaths.png").exists():
        print(f"shark deaths, planner vs epsilon: {out / 'deaths.png'}")
    states = sorted(out.glob("states_*.png"))
    if states:
        print(f"per-agent states (arrows, visits, Q - Q*): {out / 'states_<agent>.png'} ({len(states)} agents)")


def _report_goldfish(out: Path, at=None, seed_index: int = 0) -> int:
    """Re-reports a finished study from its files (its config and CSVs; nothing is unpickled)."""
    import json

    import yaml

    from gats_rl.study import report_study
    from gats_rl.study.report import load_results

    if (out / "config.yaml").exists():
        cfg = yaml.safe_load((out / "config.yaml").read_text())
        wall = None
    elif (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
        cfg, wall = summary["config"], summary.get("wall_s")
    else:
        raise ValueError(f"{out} holds no study: it needs config.yaml or summary.json next to returns.csv")
    if not (out / "returns.csv").exists():
        raise ValueError(f"{out} has no returns.csv to report from")
    results = load_results(out / "returns.csv", out / "errors.csv")
    if (out / "summary.json").exists():
        walls = {r["agent"]: r.get("wall_s") for r in json.loads((out / "summary.json").read_text())["agents"]}
        wall = json.loads((out / "summary.json").read_text()).get("wall_s")
        for res in results:
            res["wall_s"] = walls.get(res["agent"], float("nan"))
    print(report_study(results, cfg, out, wall)["console_table"])
    if at is not None or seed_index:
        from gats_rl.study.pictures import draw_states

        draw_states(out, cfg, at=at, seed_index=seed_index)
    _print_goldfish_files(out)
    return 0


def _cmd_presets(args) -> int:
    import yaml

    from gats_rl.config import CONFIG_DIR, available_presets, load_config

    if args.name:
        print(yaml.safe_dump(load_config(args.name), sort_keys=False))
        return 0
    print(f"presets in {CONFIG_DIR}:")
    for name in available_presets():
        with open(CONFIG_DIR / f"{name}.yaml") as f:
            first = f.readline().strip().lstrip("# ")
        print(f"  {name:24s} {first}")
    groups = sorted(p for p in CONFIG_DIR.iterdir() if p.is_dir() and any(p.glob("*.yaml")))
    if groups:
        print("config groups (a preset loads one with a `- GROUP: OPTION` entry in its `defaults:` list):")
        for group in groups:
            print(f"  {group.name + ':':24s} {', '.join(sorted(p.stem for p in group.glob('*.yaml')))}")
    return 0


def _cmd_atari_info(args) -> int:
    from gats_rl.envs import REDUCED_ACTION_SETS, atari_game_info

    info = atari_game_info(args.game)
    print(f"game: {info['rom']}")
    print(f"modes: {list(info['modes'])}")
    print(f"difficulties: {list(info['difficulties'])}")
    print(f"minimal actions: {list(info['minimal_actions'])}")
    if info["rom"] in REDUCED_ACTION_SETS:
        print(f"reduced actions: {list(REDUCED_ACTION_SETS[info['rom']])}")
    return 0


def _cmd_collect(args) -> int:
    from gats_rl.data.frames import collect_frames

    atari = {"action_set": args.action_set} if args.action_set else None
    dqn = None
    if args.policy not in ("random", "tracker"):  # a `gats-rl dqn` run dir
        from gats_rl.value import load_dqn_policy

        dqn = load_dqn_policy(args.policy)
    meta = collect_frames(args.game, args.frames, args.out, mode=args.mode, difficulty=args.difficulty,
                          policy=args.policy, dqn=dqn, eps=args.eps, seed=args.seed, atari=atari)
    print(json.dumps({k: v for k, v in meta.items() if k != "episode_returns_raw"}, indent=2))
    print(f"buffer: {Path(args.out) / 'buffer'}")
    return 0


def _cmd_gdm(args) -> int:
    import yaml

    from gats_rl.config import load_config

    if args.gdm_command == "train":
        from gats_rl.trainers.gdm import GDMDivergenceError, train_gdm

        run_dir = Path(args.run_dir)
        if args.resume and (run_dir / "config.yaml").exists():
            cfg = load_config(run_dir / "config.yaml", args.overrides)
        else:
            cfg = load_config(args.preset, args.overrides)
        if args.print_config:
            print(yaml.safe_dump(cfg, sort_keys=False))
            return 0
        print(f"gats-rl gdm train: writing to {run_dir}", flush=True)
        try:
            summary = train_gdm(cfg, run_dir, args.data, args.test_data, resume=args.resume)
        except GDMDivergenceError as err:
            print(f"gats-rl gdm train: error: {err}", file=sys.stderr)
            return 1
        print(json.dumps(summary, indent=2))
        print(f"logs: {run_dir / 'logs'}\nimages: {run_dir / 'images'}")
        return 0
    if args.gdm_command == "eval":
        from gats_rl.world_model import evaluate_gdm

        res = evaluate_gdm(args.run_dir, args.data, dqn=args.dqn, steps=args.steps, sequences=args.sequences,
                           rp_transitions=args.rp_transitions, seed=args.seed, out_dir=args.out)
        out = Path(args.out) if args.out else Path(args.run_dir) / "eval"
        print(json.dumps({k: res[k] for k in ("l1", "l2", "copy_last_l1", "copy_last_l2")}, indent=2))
        print(json.dumps({"changed_pixels": {k: res["changed"][k] for k in ("l2", "copy_last_l2", "recall")}}))
        if "pong_objects" in res:
            print(json.dumps({"pong_objects": {k: res["pong_objects"][k] for k in
                                               ("ball_error_px", "copy_last_ball_error_px", "ball_drawn")}}))
        print(json.dumps(res["reward_predictor"]))
        print((out / "eval.md").read_text())
        print(f"written: {out / 'eval.json'}, {out / 'eval.md'}, {out / 'l1_l2.png'}, {out / 'confusion.png'}")
        return 0
    if args.gdm_command == "export":
        from gats_rl.world_model import export_world_model

        path = export_world_model(args.run_dir, args.out, critic=args.with_critic)
        print(f"written: {path} ({path.stat().st_size / 2**20:.1f} MB), {path.parent / 'config.yaml'}")
        return 0
    if args.gdm_command == "tree-error":
        from gats_rl.world_model.tree_error import measure_tree_errors

        res = measure_tree_errors(args.run_dir, depths=args.depths, states=args.states, dqn=args.dqn,
                                  gamma=args.gamma, seed=args.seed, out_dir=args.out)
        out = Path(args.out) if args.out else Path(args.run_dir) / "tree_error"
        print((out / "tree_error.md").read_text())
        print(f"written: {out / 'tree_error.json'}, {out / 'tree_error.md'} ({res['states']} states)")
        return 0
    from gats_rl.world_model import plot_rollouts

    res = plot_rollouts(args.run_dir, args.data, args.out, sequences=args.sequences, length=args.length,
                        seed=args.seed, truth=args.truth)
    print(f"written: {res['path']}")
    return 0


def _disk_full(err: BaseException) -> bool:
    """An OSError ENOSPC / EDQUOT, or torch's writer's RuntimeError for one (it does not keep the errno)."""
    import errno

    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(err, RuntimeError) and "No space left on device" in str(err)


def _resume_command(args, run_dir, argv) -> str:
    if args.command == "gdm":  # (the data folders again, and --resume)
        return " ".join(["gats-rl", *[a for a in argv if a != "--resume"], "--resume"])
    return f"gats-rl {args.command} --resume {run_dir}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    commands = {"dqn": _cmd_dqn, "gats": _cmd_gats, "presets": _cmd_presets, "atari-info": _cmd_atari_info,
                "collect": _cmd_collect, "gdm": _cmd_gdm, "goldfish": _cmd_goldfish}
    try:
        return commands[args.command](args)
    except KeyboardInterrupt as stop:
        from gats_rl.trainers.run import RunInterrupted

        if isinstance(stop, RunInterrupted):
            print(f"gats-rl {args.command}: interrupted at {stop.at}; checkpoint written; resume with: "
                  f"{_resume_command(args, stop.run_dir, sys.argv[1:] if argv is None else argv)}", file=sys.stderr)
        else:
            print(f"gats-rl {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileExistsError) as err:
        print(f"gats-rl {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyError as err:  # a preset of the user's that lacks a setting the command reads
        print(f"gats-rl {args.command}: error: the config lacks the setting {err}; compare it with "
              f"`gats-rl presets NAME`", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"gats-rl {args.command}: error: out of memory: a setting asks for more memory than this machine "
              f"has; lower the batch, buffer or network sizes", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as err:
        if isinstance(err, RuntimeError) and "can't allocate memory" in str(err):
            # torch's allocator refusing one allocation (its message has the size asked for)
            tried = str(err).split("you tried to allocate", 1)[-1].split(".")[0].strip()
            print(f"gats-rl {args.command}: error: out of memory: a setting asks torch to allocate {tried}, more than "
                  f"this machine has; lower the batch, buffer or network sizes", file=sys.stderr)
            return 2
        if not _disk_full(err):
            raise
        where = f" ({err.filename})" if getattr(err, "filename", None) else ""
        print(f"gats-rl {args.command}: error: the disk is full{where}: free some space, then resume the run "
              f"(its last checkpoint is whole: checkpoints are written to a temporary file and renamed)",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
