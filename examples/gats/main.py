"""GATS, Algorithm 1 of the paper, as explicit phases on TorchRL parts.

    python examples/gats/main.py                          # Goldfish, exact model, depth 2 (config.yaml), ~30 s on CPU
    python examples/gats/main.py planner.depth=4 dyna.enabled=true
    python examples/gats/main.py planner.model=gdm        # Pong + learned GDM (config_gdm.yaml), ~5 min on CPU

The policy is a ``TensorDictSequential`` of stages that talk through tensordict keys:
``TreeSearchPolicy`` (``argmax_a Xi(x, a)`` of a depth-H tree on the model env, leaves
bootstrapped by Q or Q') -> ``DynaQStage`` (stores generated transitions) ->
``OptimisticAction`` (``argmax Xi + C``) -> ``EGreedyModule``. A TorchRL ``Collector``
runs it; each batch is then followed by the learning phases of Algorithm 1: world model
(GDM + RP), Q (Double DQN), Q', and the optimism bonus network C. A phase whose part is
off (the exact model needs no world model) is skipped. Phase timings
(``torchrl._utils.timeit``) are printed at the end and logged under ``time/``. These
are the phases of :class:`gats_rl.trainers.gats.GATSTrainer` (``gats-rl gats``), built
by the same builders, without its checkpoints and resume; here each phase runs all of a
batch's updates together, where the trainer interleaves them (a Q' step after each
world-model step, a C step after each Q step), so a seed gives another run than the
trainer's.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl._utils import timeit
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from utils import evaluate_planner, load_example_config, log_episodes, log_means, make_logger  # noqa: E402

from gats_rl.envs.factory import make_env  # noqa: E402
from gats_rl.planners import PlanningSwitch  # noqa: E402
from gats_rl.trainers.builders import (  # noqa: E402  (the builders `gats-rl gats` uses)
    POLICY_OUTPUT_KEYS,
    UpdateSchedule,
    make_buffer,
    make_collector,
    make_dyna,
    make_egreedy,
    make_model_env,
    make_optimism,
    make_planner,
    make_q_prime,
    make_world_model,
    sample_batch,
    update_bonus_network,
)
from gats_rl.value import DQNLearner, make_q_network  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    cfg = load_example_config(sys.argv[1:] if argv is None else argv)
    seed, device = int(cfg["seed"]), torch.device(cfg["device"])
    torch.manual_seed(seed)
    env = make_env(cfg, seed=seed)
    q = make_q_network(cfg, env).to(device)
    learner = DQNLearner(q, env.action_spec, cfg)                # Q: DQNLoss + target updater + optimiser
    world_model = make_world_model(cfg, env)                     # GDM + critic + RP learner, None: exact model
    q_prime = make_q_prime(cfg, env, q, world_model)             # Q' on generated frames, or None
    planner = make_planner(cfg, make_model_env(cfg, env, world_model), q_prime.network if q_prime else q)
    buffer = make_buffer(cfg)
    dyna, generated = make_dyna(cfg, planner)                    # Dyna-Q stage and its buffer, or None
    bonus, c_learner, optimistic = make_optimism(cfg, env, planner, world_model)
    greedy = make_egreedy(cfg, env.action_spec, eps=0.0 if optimistic else None)  # optimism replaces epsilon
    frames = 0  # read by the warm-up switch below
    stages = TensorDictSequential(*[s for s in (planner, dyna, optimistic) if s is not None])
    start = int(cfg["planner"].get("start_frames") or 0)        # act on Q alone during a warm-up (authors' code)
    actor = PlanningSwitch(q, stages, ready=lambda: frames >= start)
    collector = make_collector(cfg, env, TensorDictSequential(actor, greedy), reuse_batch=True)  # each batch is stored at once
    logger = make_logger(cfg, "GATS")
    ucfg, wcfg, ecfg = cfg["updates"], cfg.get("world_model") or {}, cfg["eval"]
    q_schedule = UpdateSchedule(ucfg["update_every"], start=int(ucfg.get("learning_starts", 0)))
    wm_schedule = UpdateSchedule(wcfg.get("update_every", 1), start=int(wcfg.get("learning_starts", 0)))
    counts = Counter()  # updates per phase
    last_eval, eval_every = 0, int(ecfg.get("every_frames") or 0)
    total = len(collector) * int(cfg["collector"]["frames_per_batch"])  # total_frames rounded up to whole batches
    bar = tqdm(total=total, unit="frame", disable=not cfg["logger"]["progress"])
    timeit.reset()

    timeit.mark_start("1_collect")  # the collector steps env and planner inside `for`: time it between batches
    for data in collector:  # 1. act through the planner, store the real transitions
        timeit.mark_end("1_collect")
        data, n = data.reshape(-1), data.numel()
        with timeit("1_store"):
            buffer.extend(data.exclude(*POLICY_OUTPUT_KEYS))
        frames += n
        greedy.step(n)
        log_episodes(logger, data, frames)
        wm_metrics, q_losses, gaps, c_losses = [], [], [], []
        if world_model is not None:  # 2. GDM + RP: one step per `world_model.update_every` frames
            with timeit("2_world_model"):
                wm_metrics = [m for _ in range(wm_schedule(frames, n)) if (m := world_model.update(buffer))]
        with timeit("3_q"):  # 3. Q: Double DQN on real (+ Dyna-Q generated) transitions
            batches = [sample_batch(cfg, buffer, dyna, generated).to(device) for _ in range(q_schedule(frames, n))]
            q_losses = [learner.update(b) for b in batches]
        if q_prime is not None:  # 4. Q': towards Q on generated frames, once per world-model step
            with timeit("4_q_prime"):
                gaps = [q_prime.update(buffer.sample().to(device)) for _ in wm_metrics]
        if c_learner is not None:  # 5. bonus network C: DQN on the Wasserstein bonus of the Q batches
            with timeit("5_bonus"):
                c_losses = [update_bonus_network(bonus, c_learner, b) for b in batches]
        if q_losses:
            collector.update_policy_weights_()  # no-op in one process; syncs workers' copies otherwise
        counts.update(world_model=len(wm_metrics), q=len(q_losses), q_prime=len(gaps), bonus=len(c_losses))
        scalars = {"train/loss": q_losses, "q_prime/q_gap": gaps, "optimism/loss": c_losses}
        scalars.update({key: [m[key] for m in wm_metrics] for key in (wm_metrics[0] if wm_metrics else {})})
        log_means(logger, frames, scalars)
        if eval_every and (frames - last_eval >= eval_every or frames == total):
            last_eval = frames
            with timeit("6_eval"):
                ret = evaluate_planner(cfg, planner, dyna, seed=seed + 10_000 + frames)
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
    return {"frames": frames, "updates": dict(counts), "buffer": buffer, "learner": learner, "world_model": world_model,
            "q_prime": q_prime, "c_learner": c_learner, "generated": generated, "timings": timings,
            "log_dir": Path(logger.log_dir) / logger.exp_name}


if __name__ == "__main__":
    main()
