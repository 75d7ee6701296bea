"""What tensordict's per-output ``from_any`` check costs, and what ``gats_rl``'s fast path saves.

``gats_rl/_tensordict_compat.py`` routes ``TensorDict.from_any`` of a plain tensor past an
``importlib.util.find_spec("pandas")`` call that tensordict 0.14 makes for every output a
``TensorDictModule`` writes. This times the same calls with tensordict's original
``from_any`` and with the fast path, interleaved round by round (the switch is flipped
between samples); the ratio is per round, original / fast:

  * ``find_spec``: the file-system search alone (us per call);
  * ``module``: one ``TensorDictModule(nn.Linear(8, 8))`` call at batch 1 (pure overhead);
  * ``dqn-pong``: the DQN trainer's acting policy (Nature CNN + epsilon-greedy) at 1 env;
  * ``gats-goldfish-1``: the GATS trainer's depth-1 planner policy on 4 Goldfish fish
    (the true model, as ``benchmarks/scale.py``'s ``goldfish-1``).

    OMP_NUM_THREADS=1 python benchmarks/tensordict_fast_path.py [--repeats 7]

Writes ``benchmarks/results/tensordict_fast_path.json``.
"""

from __future__ import annotations

import importlib.util
import tempfile

import torch
from _common import (
    Column,
    default_out,
    interleaved_times,
    make_parser,
    paired_ratios,
    print_table,
    spread_cell,
    summary,
    write_results,
)
from tensordict import TensorDict
from tensordict.base import TensorDictBase
from tensordict.nn import TensorDictModule

import gats_rl.trainers  # noqa: F401  (installs the fast path)
from gats_rl.config import load_config

FAST = TensorDictBase.__dict__["from_any"]
ORIGINAL = classmethod(FAST.__func__.__wrapped__)


def _with(from_any, fn):
    def call():
        TensorDictBase.from_any = from_any
        try:
            fn()
        finally:
            TensorDictBase.from_any = FAST
    return call


def _dqn_pong():
    from gats_rl.trainers.loop import DQNTrainer

    trainer = DQNTrainer(load_config("dqn_pong", ["env.num_envs=1", "device=cpu", "logger.progress=false"]),
                         tempfile.mkdtemp())
    td = trainer.env.reset()
    return lambda: trainer.policy(td.clone())


def _goldfish():
    from gats_rl.trainers.loop import GATSTrainer

    trainer = GATSTrainer(load_config("gats_goldfish", ["planner.depth=1", "env.num_envs=4", "logger.progress=false",
                                                        "collector.init_random_frames=0"]), tempfile.mkdtemp())
    trainer._before_collect()
    td = trainer.env.reset()
    return lambda: trainer.policy(td.clone())


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=default_out("tensordict_fast_path"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    module = TensorDictModule(torch.nn.Linear(8, 8), in_keys=["x"], out_keys=["y"])
    td = TensorDict(x=torch.randn(1, 8), batch_size=[1])
    workloads = {"find_spec": lambda: importlib.util.find_spec("pandas"), "module": lambda: module(td),
                 "dqn-pong": _dqn_pong(), "gats-goldfish-1": _goldfish()}
    cases = {}
    for name, fn in workloads.items():
        cases[name, "original"] = _with(ORIGINAL, fn)
        cases[name, "fast"] = _with(FAST, fn)
    samples = interleaved_times(cases, args.repeats, warmup=2, min_sample_s=0.2)
    rows = []
    for name in workloads:
        orig, fast = samples[name, "original"], samples[name, "fast"]
        rows.append({"case": name, "original_us": summary([s * 1e6 for s in orig]),
                     "fast_us": summary([s * 1e6 for s in fast]), "original_over_fast": paired_ratios(orig, fast)})
    print_table(rows, [
        Column("case", "case", "s", 16, "<"),
        Column("original us", lambda r: spread_cell(r["original_us"], ".1f"), width=24),
        Column("fast path us", lambda r: spread_cell(r["fast_us"], ".1f"), width=24),
        Column("original / fast", lambda r: spread_cell(r["original_over_fast"], ".2f"), width=18),
    ], title=f"per call, median (min-max) of {args.repeats} interleaved rounds:")
    write_results(args.out, {"rows": rows, "repeats": args.repeats})


if __name__ == "__main__":
    main()
