"""Pong env throughput: the project's env through a TorchRL collector vs the baselines.

Compares, in one run and at the same number of envs (env steps/s summed over envs,
random actions, 84x84x4 uint8 output, frame skip 4):

  (a) a plain gymnasium loop: AtariPreprocessing + FrameStackObservation
      (1 env: a bare loop; 2 envs: gymnasium's SyncVectorEnv and AsyncVectorEnv, the faster kept)
  (b) ale-py's AtariVectorEnv (native C++ preprocessing, threaded), as ale-py starts it and
      with its threads pinned, one core each (``thread_affinity_offset=0``)
  (c) gats_rl's AtariEnv in a TorchRL ``Collector`` built by the trainers' own
      ``make_collector`` (``collector.backend: direct``; each env backend, and "auto"),
      the ``vector`` backend once more with its threads pinned (``env.atari.pin_threads``),
      and once more with TorchRL's default trajectory-id tracking (``auto_traj_ids``),
      which the direct trainers turn off
  (d) the same on 2 workers: ``Collector(backend="process", num_collectors=2)`` as
      ``make_collector`` builds it (``collector.backend: process``), each worker running
      half the envs (``auto`` backend, 1 thread), for 2+ envs; and once more with each
      worker pinned to its own core (``collector.pin_workers: true``)

and reports (c) / max(a, b) (the best of both (b) settings). Measurements are interleaved and repeated; the ratio of
each round is taken against the best baseline of the same round, and its median (and
range) over the rounds is reported, since this VM's speed drifts by ±20% from one
minute to the next. Writes ``benchmarks/results/collect.json``.

    python benchmarks/collect.py [--seconds 4] [--repeats 3] [--envs 1 2]
    python benchmarks/collect.py --overhead --envs 1 2 8   # all but the emulator, us/step
    python benchmarks/collect.py --handoff --envs 1 2 8    # the emulator step with Python work between steps
    python benchmarks/collect.py --end-of-batch --envs 8 --repeats 7   # stack + buffer write vs a lazy stack
"""

from __future__ import annotations

import os
import time

import numpy as np
from _common import (
    Column,
    default_out,
    interleaved_medians,
    make_parser,
    paired_ratios,
    print_table,
    steps_per_second,
    write_results,
)


def _gym_env():
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)
    env = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0)
    env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True)
    return gym.wrappers.FrameStackObservation(env, 4)


def bench_gym_loop(n_envs: int, seconds: float, vector: str = "sync") -> float:
    import gymnasium as gym

    rng = np.random.default_rng(0)
    if n_envs == 1:
        env = _gym_env()
        env.reset(seed=0)

        def step():
            _, _, term, trunc, _ = env.step(int(rng.integers(6)))
            if term or trunc:
                env.reset()
            return 1

    else:
        cls = gym.vector.SyncVectorEnv if vector == "sync" else gym.vector.AsyncVectorEnv
        env = cls([_gym_env for _ in range(n_envs)])
        env.reset(seed=0)

        def step():
            env.step(rng.integers(6, size=n_envs))  # autoresets by itself
            return n_envs

    rate = steps_per_second(step, seconds)
    env.close()
    return rate


def bench_ale_vector(n_envs: int, seconds: float, pin: bool = False) -> float:
    from ale_py.vector_env import AtariVectorEnv

    env = AtariVectorEnv("pong", n_envs, num_threads=n_envs, noop_max=30, repeat_action_probability=0.0,
                         thread_affinity_offset=0 if pin else -1)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        env.step(rng.integers(6, size=n_envs))
        return n_envs

    rate = steps_per_second(step, seconds)
    env.close()
    return rate


def bench_project(n_envs: int, seconds: float, backend: str, traj_ids: bool = False, pin: bool = False) -> float:
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy

    from gats_rl.envs import make_atari_env
    from gats_rl.trainers.collectors import make_collector

    env = make_atari_env("Pong", num_envs=n_envs, backend=backend, pin_threads=pin)
    env.set_seed(0)
    fpb = 128 * n_envs
    if traj_ids:  # TorchRL's defaults
        col = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=fpb, total_frames=-1, device="cpu")
    else:  # the collector the DQN and GATS trainers build
        cfg = {"collector": {"backend": "direct", "frames_per_batch": fpb, "total_frames": -1}, "device": "cpu"}
        col = make_collector(cfg, env, RandomPolicy(env.action_spec), reuse_batch=True)
    it = iter(col)
    next(it)  # warm-up: the first batch includes the carrier's set-up
    rate = steps_per_second(lambda: next(it).numel(), seconds)
    col.shutdown()
    return rate


def bench_two_workers(n_envs: int, seconds: float, pin: bool = False) -> float:
    """2 worker processes (TorchRL's ``MultiSyncCollector``), ``n_envs / 2`` envs each, built
    as the trainers build them (``collector.backend: process``: ``make_collector`` on the
    ``dqn_pong`` preset, 1 intra-op and emulator thread per worker; ``pin``: each worker
    pinned to its own core, ``collector.pin_workers``)."""
    from torchrl.envs.utils import RandomPolicy

    from gats_rl.config import load_config
    from gats_rl.envs import make_atari_env
    from gats_rl.trainers.collectors import make_collector

    probe = make_atari_env("Pong", num_envs=n_envs // 2)
    policy = RandomPolicy(probe.action_spec)
    probe.close()
    cfg = load_config("dqn_pong", [f"env.num_envs={n_envs // 2}", "collector.backend=process",
                                   "collector.num_workers=2", f"collector.frames_per_batch={128 * n_envs}",
                                   "collector.total_frames=1000000000", "collector.init_random_frames=0",
                                   f"collector.pin_workers={str(pin).lower()}"])
    col = make_collector(cfg, None, policy)
    it = iter(col)
    next(it)
    rate = steps_per_second(lambda: next(it).numel(), seconds)
    col.shutdown()
    return rate


class _StubEmulator:
    """An emulator that does no work: frames of zeros, no reward, one episode end every
    800 steps. In place of an env's backend it leaves only the per-step cost of everything
    else (the env wrapper, TorchRL's step, the policy, the collector), which this VM's
    drifting emulator speed would otherwise hide."""

    def __init__(self, n_envs: int):
        self.n, self.steps = n_envs, 0
        self.obs = np.zeros((n_envs, 4, 84, 84), dtype=np.uint8)

    def reset(self, mask, seed):
        return self.obs.copy()

    def step(self, actions):
        self.steps += 1
        term = np.zeros(self.n, dtype=bool)
        term[0] = self.steps % 800 == 0
        return self.obs.copy(), np.zeros(self.n, dtype=np.float32), term, np.zeros(self.n, dtype=bool)


def bench_overhead(n_envs: int, seconds: float, pipeline: str) -> float:
    """Microseconds per batched step of everything but the emulator (:class:`_StubEmulator`):
    ``hand`` (``step_and_maybe_reset`` and ``RandomPolicy`` in a loop), ``collector`` (the
    trainers' ``make_collector``) or ``collector_traj_ids`` (TorchRL's defaults)."""
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy

    from gats_rl.envs import make_atari_env
    from gats_rl.trainers.collectors import make_collector

    env = make_atari_env("Pong", num_envs=n_envs, backend="ale")
    env._backend = _StubEmulator(n_envs)
    env.set_seed(0)
    policy = RandomPolicy(env.action_spec)
    if pipeline == "hand":
        state = {"td": env.reset()}

        def step():
            _, state["td"] = env.step_and_maybe_reset(policy(state["td"]))
            return 1

        return 1e6 / steps_per_second(step, seconds)
    fpb = 128 * n_envs
    if pipeline == "collector":
        cfg = {"collector": {"backend": "direct", "frames_per_batch": fpb, "total_frames": -1}, "device": "cpu"}
        col = make_collector(cfg, env, policy, reuse_batch=True)
    else:
        col = Collector(env, policy, frames_per_batch=fpb, total_frames=-1, device="cpu")
    it = iter(col)
    next(it)
    rate = steps_per_second(lambda: next(it).numel() // n_envs, seconds)
    col.shutdown()
    return 1e6 / rate


def _busy(us: float):
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def bench_handoff(n_envs: int, seconds: float, backend: str, work_us: float) -> float:
    """Microseconds of one emulator step (the env's backend alone: frame skip, pooling,
    resize, stack) when ``work_us`` of Python work runs between steps, as a policy and a
    collector do; the work itself is not counted. With the ``vector`` backend the step is
    handed to ale-py's worker threads, which wait on a semaphore between steps."""
    from gats_rl.envs import make_atari_env

    env = make_atari_env("Pong", num_envs=n_envs, backend=backend)
    env.set_seed(0)
    env.reset()
    backend_ = env._backend
    actions = np.random.default_rng(0).integers(env.num_actions, size=(4096, n_envs))
    def step(i):
        _, _, term, trunc = backend_.step(actions[i % 4096])
        done = np.asarray(term) | np.asarray(trunc)
        if backend == "ale" and done.any():  # (ale-py's vector env resets its own games)
            backend_.reset(done, None)

    for i in range(20):
        step(i)
    k, stepped, t0 = 0, 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = time.perf_counter()
        step(k)
        stepped += time.perf_counter() - a
        k += 1
        if work_us:
            _busy(work_us)
    env.close()
    return stepped / k * 1e6


def handoff_table(args):
    works = (0, 150, 300)
    cases = {(n, b, w): (lambda n=n, b=b, w=w: bench_handoff(n, args.seconds, b, w))
             for n in args.envs for b in ("ale", "vector") for w in works}
    samples, med = interleaved_medians(cases, args.repeats)
    rows = []
    for (n, b, w), v in med.items():
        base = med[(n, b, 0)]
        rows.append({"envs": n, "backend": b, "work_us": w, "step_us": round(v, 1),
                     "step_us_min": round(min(samples[(n, b, w)]), 1), "step_us_max": round(max(samples[(n, b, w)]), 1),
                     "extra_us_per_us_of_work": round((v - base) / w, 2) if w else None})
    print_table(rows, [Column("envs", "envs", "d", 4), Column("backend", "backend", align="<", width=8),
                       Column("work between steps (us)", "work_us", "d"), Column("emulator step (us)", "step_us", ".0f"),
                       Column("min", "step_us_min", ".0f", 5), Column("max", "step_us_max", ".0f", 5)])
    out = args.out if args.out != default_out("collect") else default_out("collect_handoff")
    write_results(out, {"seconds": args.seconds, "repeats": args.repeats,
                        "samples": {f"{k[0]}:{k[1]}:{k[2]}": v for k, v in samples.items()}, "rows": rows})


def _step_td(n: int):
    """One collector step of ``n`` envs with the env's keys (random pixels)."""
    import torch
    from tensordict import TensorDict

    flag = torch.zeros(n, 1, dtype=torch.bool)
    nxt = {"pixels": torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8), "reward": torch.zeros(n, 1),
           "done": flag, "terminated": flag.clone()}
    return TensorDict({"pixels": torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8),
                       "action": torch.zeros(n, dtype=torch.int64), "next": TensorDict(nxt, [n])}, [n])


def _end_of_batch_rows(n: int, repeats: int, steps: int = 128) -> list[dict]:
    import torch
    from tensordict import LazyStackedTensorDict
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    tds = [_step_td(n) for _ in range(steps)]
    buffers = {k: ReplayBuffer(storage=LazyTensorStorage(8 * n * steps)) for k in ("a", "b")}
    stacked = torch.stack(tds, dim=-1).reshape(-1)
    work = {
        "stack, then write": lambda: buffers["a"].extend(torch.stack(tds, dim=-1).reshape(-1)),
        "lazy stack, then write": lambda: buffers["b"].extend(LazyStackedTensorDict.lazy_stack(tds, dim=-1).reshape(-1)),
        "stack alone": lambda: torch.stack(tds, dim=-1),
        "write alone (contiguous)": lambda: buffers["a"].extend(stacked),
    }

    def timed(f):
        t0 = time.perf_counter()
        f()
        return (time.perf_counter() - t0) * 1e3

    for f in work.values():
        f()  # warm-up: the storages allocate on their first write
    samples, med = interleaved_medians({k: (lambda f=f: timed(f)) for k, f in work.items()}, repeats)
    return [{"envs": n, "work": k, "ms_per_batch": round(med[k], 1), "us_per_frame": round(med[k] * 1e3 / (n * steps), 1),
             "ms_min": round(min(samples[k]), 1), "ms_max": round(max(samples[k]), 1)} for k in work]


def end_of_batch_table(args):
    """Milliseconds of the work at the end of a batch of 128 steps: the collector's
    ``torch.stack`` then the trainer's write to a ``LazyTensorStorage`` replay buffer, against
    the lazy stack that a collector given the buffer (``replay_buffer=...,
    extend_buffer=True``) writes instead, and each part alone."""
    rows = [row for n in args.envs for row in _end_of_batch_rows(n, args.repeats)]
    print_table(rows, [Column("envs", "envs", "d", 4), Column("work", "work", align="<", width=26),
                       Column("ms / batch of 128 steps", "ms_per_batch", ".1f"), Column("us / frame", "us_per_frame", ".1f"),
                       Column("min", "ms_min", ".0f", 5), Column("max", "ms_max", ".0f", 5)])
    out = args.out if args.out != default_out("collect") else default_out("collect_end_of_batch")
    write_results(out, {"repeats": args.repeats, "rows": rows})


COLUMNS = [
    Column("envs", "envs", "d", 4),
    Column("pipeline", "pipeline", align="<", width=24),
    Column("steps/s", "steps_per_s", ".0f", 9),
    Column("/ best of (a),(b)", "ratio_to_best_baseline", ".2f", 17),
    Column("min", "ratio_min", ".2f", 5),
    Column("max", "ratio_max", ".2f", 5),
]


def main():
    parser = make_parser(__doc__)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", default=default_out("collect"))
    parser.add_argument("--overhead", action="store_true",
                        help="instead: microseconds per step of all but the emulator (a stub emulator)")
    parser.add_argument("--handoff", action="store_true",
                        help="instead: the emulator step's own time with 0/150/300 us of Python work between steps")
    parser.add_argument("--end-of-batch", action="store_true",
                        help="instead: the end-of-batch stack and replay-buffer write, against a lazy stack")
    args = parser.parse_args()
    if args.end_of_batch:
        return end_of_batch_table(args)
    if args.overhead:
        return overhead_table(args)
    if args.handoff:
        return handoff_table(args)

    cases = {}
    for n in args.envs:
        cases[(n, "gym_loop")] = lambda n=n: bench_gym_loop(n, args.seconds, "sync")
        if n > 1:
            cases[(n, "gym_async")] = lambda n=n: bench_gym_loop(n, args.seconds, "async")
        cases[(n, "ale_vector")] = lambda n=n: bench_ale_vector(n, args.seconds)
        cases[(n, "ale_vector_pinned")] = lambda n=n: bench_ale_vector(n, args.seconds, pin=True)
        for backend in ("auto", "ale", "vector"):
            cases[(n, f"gats_rl_{backend}")] = lambda n=n, b=backend: bench_project(n, args.seconds, b)
        cases[(n, "gats_rl_vector_pinned")] = lambda n=n: bench_project(n, args.seconds, "vector", pin=True)
        cases[(n, "gats_rl_auto_traj_ids")] = lambda n=n: bench_project(n, args.seconds, "auto", traj_ids=True)
        if n > 1 and n % 2 == 0:
            cases[(n, "gats_rl_2_workers")] = lambda n=n: bench_two_workers(n, args.seconds)
            if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2:
                cases[(n, "gats_rl_2_workers_pinned")] = lambda n=n: bench_two_workers(n, args.seconds, pin=True)
    samples, med = interleaved_medians(cases, args.repeats)

    rows = []
    for n in args.envs:
        # The best baseline of each round: the faster of (a) and (b) in that round.
        base = [max(vs) for vs in zip(*(v for (m, name), v in samples.items()
                                        if m == n and name.startswith(("gym", "ale_vector"))))]
        for (m, name), v in med.items():
            if m == n:
                r = paired_ratios(samples[(m, name)], base)
                rows.append({"envs": n, "pipeline": name, "steps_per_s": round(v, 1),
                             "ratio_to_best_baseline": round(r["median"], 3),
                             "ratio_min": round(r["min"], 3), "ratio_max": round(r["max"], 3)})
    print_table(rows, COLUMNS)
    write_results(args.out, {"seconds": args.seconds, "repeats": args.repeats,
                             "samples": {f"{k[0]}:{k[1]}": v for k, v in samples.items()}, "rows": rows})


def overhead_table(args):
    pipelines = ("hand", "collector", "collector_traj_ids")
    cases = {(n, p): (lambda n=n, p=p: bench_overhead(n, args.seconds, p)) for n in args.envs for p in pipelines}
    samples, med = interleaved_medians(cases, args.repeats)
    rows = [{"envs": n, "pipeline": p, "us_per_step": round(med[(n, p)], 1),
             "us_min": round(min(samples[(n, p)]), 1), "us_max": round(max(samples[(n, p)]), 1)}
            for n in args.envs for p in pipelines]
    print_table(rows, [Column("envs", "envs", "d", 4), Column("pipeline", "pipeline", align="<", width=20),
                       Column("us/step (stub emulator)", "us_per_step", ".0f"), Column("min", "us_min", ".0f", 5),
                       Column("max", "us_max", ".0f", 5)])
    out = args.out if args.out != default_out("collect") else default_out("collect_overhead")
    write_results(out, {"seconds": args.seconds, "repeats": args.repeats,
                        "samples": {f"{k[0]}:{k[1]}": v for k, v in samples.items()}, "rows": rows})


if __name__ == "__main__":
    main()
