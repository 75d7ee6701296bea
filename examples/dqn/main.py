"""DQN / Double DQN on TorchRL parts, in the layout of TorchRL's ``sota-implementations/dqn``
(this script, its ``config.yaml``, a ``dqn_utils.py``).

    python examples/dqn/main.py                                # Goldfish gridworld (config.yaml), ~20 s on CPU
    python examples/dqn/main.py loss.double_dqn=false          # plain DQN; any `key.sub=value` override works
    python examples/dqn/main.py env.name=Pong                  # Atari (config_atari.yaml, preset dqn_pong_cpu_short)

DQN is Algorithm 1 (``gats_rl/trainers/loop.py``) with no planner and no world model: a
preset without a ``planner`` section. Its parts come from
:func:`gats_rl.trainers.loop.build_parts` on a run folder: env, Q network
(``QValueActor``), epsilon-greedy, ``Collector``, replay buffer and ``DQNLearner``
(``DQNLoss`` + target updater + optimiser); then ``for data in collector`` runs the
phases that DQN has. Phase timings (``torchrl._utils.timeit``) are printed at the end.
This is the run ``gats-rl dqn --preset examples/dqn/config.yaml`` makes for the same
seed and config (a test compares them).
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl._utils import timeit
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dqn_utils import load_example_config  # noqa: E402

from gats_rl.trainers.loop import DQNTrainer, default_run_dir, log_phase_timings  # noqa: E402


def main(argv: list[str] | None = None, run_dir: str | Path | None = None) -> dict:
    cfg = load_example_config(sys.argv[1:] if argv is None else argv)
    loop = DQNTrainer(cfg, run_dir or default_run_dir(cfg))  # run folder, seed, parts
    collector = loop.make_collector()                      # Q -> epsilon-greedy, in a TorchRL Collector
    bar = tqdm(total=loop.total, unit="frame", disable=not cfg["logger"]["progress"])
    timeit.reset()

    timeit.mark_start("1_collect")  # the collector steps the env inside `for`: time it between batches
    for data in collector:
        timeit.mark_end("1_collect")
        with timeit("2_store"):  # the batch into the replay buffer; epsilon annealed by frames
            data = loop.store(data)
        with timeit("3_q_update"):  # one gradient step per `update_every` frames past `learning_starts`
            loop.update_q(data.numel())
        loop.sync_weights(collector)  # no-op in one process; syncs workers' copies otherwise
        with timeit("4_eval"):
            ret = loop.evaluate_if_due()
        if ret is not None:
            bar.set_postfix(eval_return=f"{ret:.3f}", refresh=False)
        loop.checkpoint_if_due()
        bar.update(data.numel())
        timeit.mark_start("1_collect")
    bar.close()
    collector.shutdown()

    summary = loop.finish()
    timings = log_phase_timings(loop.run, loop.counters["frames"])
    return {"summary": summary, "loop": loop, "timings": timings, "run_dir": loop.run_dir}


if __name__ == "__main__":
    main()
