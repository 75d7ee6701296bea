"""DQN / Double DQN on TorchRL parts, in the layout of TorchRL's ``sota-implementations/dqn``.

    python examples/dqn/main.py                                # Goldfish gridworld (config.yaml), ~20 s on CPU
    python examples/dqn/main.py loss.double_dqn=false          # plain DQN; any `key.sub=value` override works
    python examples/dqn/main.py env.name=Pong                  # Atari (config_atari.yaml, preset dqn_pong_cpu_short)

Shows the loop of :class:`gats_rl.trainers.dqn.DQNTrainer` (``gats-rl dqn``) as explicit
steps: env, Q network, epsilon-greedy, ``Collector``, replay buffer, ``DQNLearner``
(``DQNLoss`` + target updater + optimiser), then ``for data in collector``. Scalars go
to a ``torchrl.record.loggers`` CSV logger; phase timings (``torchrl._utils.timeit``)
are printed at the end. No checkpoints or resume here: ``gats-rl dqn`` has them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl._utils import timeit
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from utils import load_example_config, log_episodes, make_logger  # noqa: E402

from gats_rl.envs.factory import make_env  # noqa: E402
from gats_rl.trainers.builders import (  # noqa: E402  (the builders `gats-rl dqn` uses)
    UpdateSchedule,
    evaluate_policy,
    make_buffer,
    make_collector,
    make_egreedy,
)
from gats_rl.value import DQNLearner, make_q_network  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    cfg = load_example_config(sys.argv[1:] if argv is None else argv)
    seed, device = int(cfg["seed"]), torch.device(cfg["device"])
    torch.manual_seed(seed)
    env = make_env(cfg, seed=seed)                       # Goldfish: 16 fish as one batched env
    q = make_q_network(cfg, env).to(device)              # QValueActor: writes action, action_value
    greedy = make_egreedy(cfg, env.action_spec)          # annealed epsilon, stepped by frames
    collector = make_collector(cfg, env, TensorDictSequential(q, greedy), reuse_batch=True)  # each batch is stored at once
    buffer = make_buffer(cfg)
    learner = DQNLearner(q, env.action_spec, cfg)        # DQNLoss (double_dqn) + Hard/SoftUpdate + optimiser
    logger = make_logger(cfg, "DQN")
    ucfg, ecfg = cfg["updates"], cfg["eval"]
    schedule = UpdateSchedule(ucfg["update_every"], start=int(ucfg.get("learning_starts", 0)))
    frames, updates, last_eval, eval_every = 0, 0, 0, int(ecfg.get("every_frames") or 0)
    total = len(collector) * int(cfg["collector"]["frames_per_batch"])  # total_frames rounded up to whole batches
    bar = tqdm(total=total, unit="frame", disable=not cfg["logger"]["progress"])
    timeit.reset()

    timeit.mark_start("1_collect")  # the collector steps the env inside `for`: time it between batches
    for data in collector:
        timeit.mark_end("1_collect")
        data, n = data.reshape(-1), data.numel()
        with timeit("2_store"):  # the policy's outputs are recomputed by the loss: no need to store them
            buffer.extend(data.exclude("action_value", "chosen_action_value"))
        frames += n
        greedy.step(n)
        log_episodes(logger, data, frames)
        # One gradient step per `update_every` frames once `learning_starts` frames are stored.
        with timeit("3_q_update"):
            losses = [learner.update(buffer.sample().to(device)) for _ in range(schedule(frames, n))]
        if losses:
            updates += len(losses)
            collector.update_policy_weights_()  # no-op in one process; syncs workers' copies otherwise
            logger.log_scalar("train/loss", float(torch.stack(losses).mean()), frames)
        logger.log_scalar("train/eps", float(greedy.eps), frames)
        if eval_every and (frames - last_eval >= eval_every or frames == total):
            last_eval = frames
            with timeit("4_eval"):
                ret = evaluate_policy(cfg, q, seed=seed + 10_000 + frames)
            logger.log_scalar("eval/return", ret, frames)
            bar.set_postfix(eval_return=f"{ret:.3f}", refresh=False)
        bar.update(n)
        timeit.mark_start("1_collect")
    bar.close()
    collector.shutdown()

    timings = {k: v for k, v in timeit.todict(percall=False).items() if v > 0}  # total seconds per phase
    for name, seconds in timings.items():
        logger.log_scalar(f"time/{name}", seconds, frames)
    print("time per phase:", ", ".join(f"{k} {v:.2f} s" for k, v in sorted(timings.items())))
    return {"frames": frames, "updates": updates, "buffer": buffer, "learner": learner, "timings": timings,
            "log_dir": Path(logger.log_dir) / logger.exp_name}


if __name__ == "__main__":
    main()
