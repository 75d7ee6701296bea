"""Collection throughput of the GATS policy on 1 and 2 workers (docs/scaling.md).

Frames/s collected by TorchRL's ``Collector`` (``collector.backend``: ``direct`` with 1
worker, ``process`` and ``ray`` with 2), frozen weights, no learning, for:

  * GATS-1 and GATS-2 with the true model on Goldfish (``gats_goldfish``, 4 fish per worker);
  * GATS-1 on Pong with the full-width GDM + RP (``gats_pong``, one env per worker, the
    planner from the first step): the planner-bound case, where 2 workers on 2 cores
    should approach 2x (goal >= 1.7x).

Each case builds the trainer's own policy (``GATSTrainer``) and collector
(``make_collector``), lets one batch go by (worker start, warm-up), then times the next
``--batches`` batches. Cases run one after another, each ``--repeats`` times, interleaved
round by round; the ratio is per round, against ``direct`` of the same round.

The ``2 x direct`` row is the machine's own ceiling for 2 workers, measured in the same
round: two independent processes, each running the ``direct`` case, timed from a common
start (a barrier after their warm-up batch), their frames/s summed. No collector joins
them, so ``vs 2 x direct`` of a 2-worker backend is what the backend itself keeps of what
the cores give (the faster process runs alone for its last moments: the ceiling is a
slight overestimate). Where the ceiling itself falls below 2x, the shortfall is the
machine's, not the collector's. ``--no-ceiling`` skips it.

    OMP_NUM_THREADS=1 python benchmarks/scale.py [--cases goldfish-1 goldfish-2 pong-1] [--repeats 2] [--no-ray] [--no-ceiling]

Writes ``benchmarks/results/scale.json``.
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import statistics
import tempfile
import time

import torch
from _common import (
    Column,
    default_out,
    make_parser,
    print_table,
    spread_cell,
    summary,
    write_results,
)

from gats_rl.config import load_config
from gats_rl.trainers.collectors import make_collector
from gats_rl.trainers.loop import GATSTrainer

CASES = {
    # name: (preset, overrides, frames per batch)
    "goldfish-1": ("gats_goldfish", ["planner.depth=1", "env.num_envs=4"], 64),
    "goldfish-2": ("gats_goldfish", ["planner.depth=2", "env.num_envs=4"], 64),
    "pong-1": ("gats_pong", ["planner.depth=1", "planner.start_frames=0", "env.num_envs=1", "device=cpu"], 8),
}


def frames_per_s(case: str, backend: str, workers: int, batches: int, barrier=None) -> float:
    """Collected frames/s of ``case`` on ``backend`` with ``workers`` workers, over ``batches``
    batches after one warm-up batch (then ``barrier.wait()``, when given)."""
    preset, overrides, fpb = CASES[case]
    cfg = load_config(preset, [*overrides, f"collector.backend={backend}", f"collector.num_workers={workers}",
                               f"collector.frames_per_batch={fpb}", "collector.init_random_frames=0",
                               f"collector.total_frames={fpb * (batches + 1)}", "logger.progress=false",
                               "collector.ray.num_cpus=2", "eval.every_frames=0", "checkpoint.every_frames=0"])
    with tempfile.TemporaryDirectory() as d:
        trainer = GATSTrainer(cfg, d)
        trainer._before_collect()
        collector = make_collector(cfg, trainer.env, trainer.policy)
        try:
            it = iter(collector)
            next(it)  # workers started, warmed up
            if barrier is not None:
                barrier.wait()
            t0 = time.perf_counter()
            frames = 0
            for data in it:
                frames += data.numel()
            return frames / (time.perf_counter() - t0)
        finally:
            collector.shutdown()


def _independent_direct(case: str, batches: int, barrier, queue) -> None:
    torch.set_num_threads(1)
    queue.put(frames_per_s(case, "direct", 1, batches, barrier))


def independent_frames_per_s(case: str, batches: int, processes: int = 2) -> float:
    """Summed frames/s of ``processes`` independent ``direct`` runs of ``case`` timed from a
    common start: what the machine gives that many workers with no collector between them."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_independent_direct, args=(case, batches, barrier, queue)) for _ in range(processes)]
    for p in procs:
        p.start()
    try:
        return sum(queue.get(timeout=900) for _ in procs)
    finally:
        for p in procs:
            p.join(timeout=60)


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batches", type=int, default=6, help="batches timed per run (after one warm-up batch)")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-ceiling", action="store_true", help="skip the 2 x direct row (two independent processes)")
    ap.add_argument("--out", default=default_out("scale"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    backends = [("direct", 1), ("process", 2)]
    if not args.no_ray and importlib.util.find_spec("ray") is not None:
        backends.append(("ray", 2))
    ceiling = ("2 x direct", 2)
    measured = backends + ([] if args.no_ceiling else [ceiling])
    rows = []
    for case in args.cases:
        samples = {b: [] for b in measured}
        for _ in range(args.repeats):
            for b in measured:
                rate = (independent_frames_per_s(case, args.batches) if b == ceiling
                        else frames_per_s(case, *b, args.batches))
                samples[b].append(rate)
        base = samples[("direct", 1)]
        for b in measured:
            ratios = [s / r for s, r in zip(samples[b], base)]
            of_ceiling = (summary([s / c for s, c in zip(samples[b], samples[ceiling])])
                          if ceiling in samples and b[1] == 2 and b != ceiling else None)
            rows.append({"case": case, "backend": b[0], "workers": b[1], "frames_per_s": summary(samples[b]),
                         "median_frames_per_s": statistics.median(samples[b]), "vs_direct": summary(ratios),
                         "vs_ceiling": of_ceiling})
    print_table(rows, [
        Column("case", "case", "s", 10), Column("backend", "backend", "s", 10), Column("workers", "workers", "d"),
        Column("frames/s", lambda r: spread_cell(r["frames_per_s"], ".1f"), width=22),
        Column("vs 1 worker", lambda r: spread_cell(r["vs_direct"], ".2f"), width=20),
        Column("vs 2 x direct", lambda r: spread_cell(r["vs_ceiling"], ".2f"), width=20),
    ], title=f"collected frames/s, frozen weights (median (min-max) of {args.repeats} rounds):")
    write_results(args.out, {"rows": rows, "repeats": args.repeats, "batches": args.batches})


if __name__ == "__main__":
    main()
