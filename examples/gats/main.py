"""GATS, Algorithm 1 of the paper, phase by phase: the loop of ``gats_rl/trainers/loop.py``
spelled out, in the layout of TorchRL's ``sota-implementations`` (this script, its
``config.yaml``, a ``gats_utils.py``).

    python examples/gats/main.py                          # Goldfish, exact model, depth 2 (config.yaml), ~30 s on CPU
    python examples/gats/main.py planner.depth=4 dyna.enabled=true
    python examples/gats/main.py planner.model=gdm        # Pong + learned GDM (config_gdm.yaml), ~5 min on CPU

The parts come from :func:`gats_rl.trainers.loop.build_parts`, on a run folder
(``logger.log_dir/<exp_name>-<time>``): the policy is a ``TensorDictSequential`` of stages
that talk through tensordict keys, ``TreeSearchPolicy`` (``argmax_a Xi(x, a)`` of a
depth-H tree on the model env, leaves bootstrapped by Q or Q') -> ``DynaQStage``
(stores generated transitions) -> ``OptimisticAction`` (``argmax Xi + C``) ->
``EGreedyModule``. A TorchRL ``Collector`` runs it. Each batch is followed by the
learning phases; a phase whose part is off (the exact model needs no world model) does
nothing. Phase timings (``torchrl._utils.timeit``) are printed at the end and logged
under ``time/``.

This is the run ``gats-rl gats --preset examples/gats/config.yaml`` makes for the same
seed and config: the same episodes, logs and final weights (a test compares them).
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl._utils import timeit
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gats_utils import load_example_config  # noqa: E402

from gats_rl.trainers.loop import GATSTrainer, default_run_dir, log_phase_timings  # noqa: E402


def main(argv: list[str] | None = None, run_dir: str | Path | None = None) -> dict:
    cfg = load_example_config(sys.argv[1:] if argv is None else argv)
    # The run folder, its seed, and every part: env, Q (QValueActor), epsilon-greedy, planner,
    # Dyna-Q stage, optimism stage, world model, Q', DQNLearner (DQNLoss + target updater + optimiser),
    # replay buffers.
    loop = GATSTrainer(cfg, run_dir or default_run_dir(cfg))
    collector = loop.make_collector()  # the policy: planner -> Dyna-Q -> optimism -> epsilon-greedy
    bar = tqdm(total=loop.total, unit="frame", disable=not cfg["logger"]["progress"])
    timeit.reset()

    timeit.mark_start("1_collect")  # the collector steps env and planner inside `for`: time it between batches
    for data in collector:  # 1. collect
        timeit.mark_end("1_collect")
        with timeit("2_store"):  # real transitions into the replay buffer, epsilon, episode log
            data = loop.store(data)
        n = data.numel()
        with timeit("3_world_model"):  # GDM + RP steps, each followed by a Q' step
            loop.update_world_model(n)
        with timeit("4_q"):  # Double DQN on real (+ Dyna-Q generated) batches, each followed by a C step
            loop.update_q(n)
        loop.sync_weights(collector)  # 5. no-op in one process; the workers' copies otherwise
        with timeit("6_eval"):  # greedy episodes of the planner, every eval.every_frames
            ret = loop.evaluate_if_due()
        if ret is not None:
            bar.set_postfix(eval_return=f"{ret:.3f}", refresh=False)
        with timeit("7_checkpoint"):  # one atomic run state, every checkpoint.every_frames
            loop.checkpoint_if_due()
        bar.update(n)
        timeit.mark_start("1_collect")
    bar.close()
    collector.shutdown()

    summary = loop.finish()  # last checkpoint, episode_returns.csv, eval_returns.csv, summary.json, returns.png
    timings = log_phase_timings(loop.run, loop.counters["frames"])
    return {"summary": summary, "loop": loop, "timings": timings, "run_dir": loop.run_dir}


if __name__ == "__main__":
    main()
