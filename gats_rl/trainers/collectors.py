"""Collectors of the loop: TorchRL's ``Collector`` on ``collector.backend`` (one process,
TorchRL's multi-process workers, or Ray actors; ``docs/scaling.md``), the workers' env
factory and core pinning, Ray's settings, the weight checksum that shows which weights a
worker acted with, and the labels that keep trajectory ids unique across workers.
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector

from gats_rl.envs.factory import make_env

__all__ = ["COLLECTOR_BACKENDS", "collector_backend", "make_collector", "WeightChecksum", "label_workers",
           "worker_cores", "ray_init_config", "EnvFactory",
           "set_ray_weight_sync_timeout"]


class EnvFactory:
    """Picklable env constructor for collector workers (spawned processes or Ray actors).

    It runs in the worker, so it also sets the worker's intra-op threads
    (``collector.worker_threads``, default 1): small networks on several workers of a few
    cores only lose to threads that contend. For the same reason an Atari env's emulator
    threads (the ``vector`` backend's pool, ``env.atari.num_threads``) default to that
    number in a worker, not to one per core: 2 workers on 2 cores would otherwise run 4.

    With ``index`` set (``collector.pin_workers``), the worker pins itself to its own
    ``threads`` cores before it builds the env (see :func:`worker_cores`), so that the
    threads it starts (emulator, intra-op) inherit them."""

    def __init__(self, cfg, seed, threads: int | None = 1, index: int | None = None):
        self.cfg, self.seed, self.threads, self.index = cfg, seed, threads, index

    def __call__(self):
        cfg = self.cfg
        if self.index is not None:
            os.sched_setaffinity(0, worker_cores(self.index, int(self.threads or 1)))
        if self.threads:
            torch.set_num_threads(int(self.threads))
            env_cfg = cfg["env"]
            atari = env_cfg.get("atari") or {}
            # (the 'ale' backend steps its games in the worker's own thread: nothing to set)
            if env_cfg["name"] != "goldfish" and atari.get("num_threads") is None and atari.get("backend") != "ale":
                cfg = {**cfg, "env": {**env_cfg, "atari": {**atari, "num_threads": int(self.threads)}}}
        return make_env(cfg, seed=self.seed)


def worker_cores(index: int, threads: int = 1, cores=None) -> set[int]:
    """The cores worker ``index`` is pinned to under ``collector.pin_workers``: the next
    ``threads`` of ``cores`` (default: those this process may run on), round-robin, so
    that workers 0, 1, ... on a machine with at least ``workers * threads`` cores share none.

    Why pin: a worker's Python thread and its emulator thread hand each step to each other,
    and pinned they stay on one core with their data. The effect on the 2-core VM of
    ``docs/benchmarks.md`` is small: 2 Pong workers (4 envs, 1 emulator thread each) collected
    0.75–0.82 of ale-py's 8-env loop pinned against 0.77–0.80 unpinned."""
    cores = sorted(os.sched_getaffinity(0) if cores is None else cores)
    return {cores[(index * threads + j) % len(cores)] for j in range(threads)}


#: ``collector.backend`` values: one process, TorchRL's multi-process collector, Ray actors.
COLLECTOR_BACKENDS = ("direct", "process", "ray")


def collector_backend(cfg: dict) -> tuple[str, int]:
    """``(backend, workers)`` of ``cfg["collector"]``; ``num_workers > 1`` without a backend
    means ``process`` (what older presets meant)."""
    c = cfg["collector"]
    workers = int(c["num_workers"] or 1)
    backend = c["backend"] or ("process" if workers > 1 else "direct")
    if backend not in COLLECTOR_BACKENDS:
        raise ValueError(f"collector.backend must be one of {COLLECTOR_BACKENDS}, got {backend!r}")
    if backend == "direct" and workers != 1:
        raise ValueError(f"collector.backend 'direct' runs one worker in this process, got collector.num_workers="
                         f"{workers}: use backend 'process' or 'ray' for several")
    if backend != "direct" and int(c["frames_per_batch"]) % workers:
        raise ValueError(f"collector.frames_per_batch ({c['frames_per_batch']}) must be a multiple of "
                         f"collector.num_workers ({workers}): each worker collects an equal share of a batch")
    if c["pin_workers"]:
        if backend == "direct":
            raise ValueError("collector.pin_workers pins each collector worker process to its own cores; backend "
                             "'direct' has no worker processes: use backend 'process' or 'ray', or pin_workers=false")
        if not hasattr(os, "sched_setaffinity"):
            raise ValueError("collector.pin_workers needs os.sched_setaffinity (Linux); set pin_workers=false here")
    atari = (cfg.get("env") or {}).get("atari") or {}
    if backend != "direct" and atari.get("pin_threads") and not c["pin_workers"]:
        raise ValueError(f"env.atari.pin_threads with collector.backend {backend!r} would pin every worker's "
                         "emulator threads to the same first cores: set collector.pin_workers=true as well (each "
                         "worker's threads then stay on its own cores), or env.atari.pin_threads=false")
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ValueError("collector.backend 'ray' needs Ray, which is not installed: pip install -e '.[ray]' "
                             "(or pip install 'ray>=2.50')")
    return backend, workers


def ray_init_config(cfg: dict) -> dict:
    """``ray.init`` keywords from ``collector.ray``: a local cluster of ``num_cpus`` with no
    dashboard by default, or an existing one at ``address`` ("auto", "ray://host:10001")."""
    r = cfg["collector"]["ray"]
    threads = str(int(cfg["collector"]["worker_threads"] or 1))
    out = {"include_dashboard": bool(r["include_dashboard"]), "ignore_reinit_error": True,
           # Ray's workers get one intra-op thread each unless told otherwise.
           "runtime_env": {"env_vars": {"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}}}
    if r["address"]:
        out["address"] = r["address"]
    elif r["num_cpus"]:
        out["num_cpus"] = int(r["num_cpus"])
    return out


def set_ray_weight_sync_timeout(seconds: float) -> None:
    """How long this (the sending) process waits for the Ray actors to join the weight sync.

    TorchRL 0.14's ``RayWeightSyncScheme`` builds its Gloo group with a module constant of
    60 s (``torchrl.weight_update._ray._DIST_TIMEOUT``; its ``timeout`` argument, documented
    as 300 s, is not used there). Actors that import torch on a loaded machine took longer
    (a CI run beside a training job failed so), and there is no public knob: set it here."""
    import datetime

    from torchrl.weight_update import _ray

    if hasattr(_ray, "_DIST_TIMEOUT"):  # a later TorchRL without it: nothing to do
        _ray._DIST_TIMEOUT = datetime.timedelta(seconds=seconds)


def make_collector(cfg: dict, env, policy, *, frames_done: int = 0, reuse_batch: bool = False):
    """A TorchRL ``Collector`` of ``policy`` for what is left of ``collector.total_frames``
    after ``frames_done``, on ``collector.backend``:

    * ``direct``: one ``Collector`` on ``env``, in this process;
    * ``process``: ``Collector(backend="process", sync=True)`` (TorchRL's
      ``MultiSyncCollector``): ``collector.num_workers`` spawned processes, each with its own
      env (seeds ``seed + 1000 * (i + 1)``) and a copy of the policy whose weights share
      memory with this process's;
    * ``ray``: ``Collector(backend="ray", sync=True)`` (TorchRL's ``RayCollector``): one Ray
      actor per worker (``collector.ray.num_cpus_per_worker`` CPUs each), weights sent on
      :meth:`update_policy_weights_`.

    Several workers yield one batch ``[workers, envs, frames_per_batch / (workers * envs)]``
    per iteration, every worker's share of it.

    ``reuse_batch`` (``direct`` only): yield the collector's own batch buffer, which the next
    batch overwrites, rather than a copy of it (TorchRL's ``return_same_td``). For loops that
    consume each batch before asking for the next, as the trainers do (copied into the
    replay buffer): it saves a copy of every batch, 57 MB of frames (``pixels`` and the next
    ``pixels``) at Pong's 8 envs x 128 steps. A loop that keeps batches must leave it off.
    """
    c = cfg["collector"]
    backend, workers = collector_backend(cfg)
    init_random = max(0, int(c["init_random_frames"] or 0) - frames_done)
    kwargs = dict(frames_per_batch=int(c["frames_per_batch"]), total_frames=int(c["total_frames"]) - frames_done,
                  init_random_frames=init_random or None, device=torch.device(cfg["device"] or "cpu"),
                  storing_device="cpu",
                  # The policies here need no env transforms (a planner holds its own model env).
                  auto_register_policy_transforms=False)
    if backend == "direct":
        return Collector(env, policy, track_traj_ids=False, return_same_td=reuse_batch, **kwargs)
    seed = int(cfg["seed"])
    threads = c["worker_threads"]
    pin = bool(c["pin_workers"])
    factories = [EnvFactory(cfg, seed + 1000 * (i + 1), threads, index=i if pin else None) for i in range(workers)]
    if backend == "process":
        # (the multi-process collector takes no track_traj_ids: its workers always track them)
        return Collector(factories, policy, backend="process", num_collectors=workers, sync=True, **kwargs)
    r = c["ray"]
    # RayCollector passes these to the Collector inside each actor, not to itself.
    inner = {"auto_register_policy_transforms": kwargs.pop("auto_register_policy_transforms")}
    if kwargs["init_random_frames"] is None:
        kwargs.pop("init_random_frames")
    options = {"ray_init_config": ray_init_config(cfg), "collector_kwargs": inner,
               "remote_configs": {"num_cpus": float(r["num_cpus_per_worker"]),
                                  "memory": int(float(r["memory_per_worker_gb"]) * 2**30)}}
    set_ray_weight_sync_timeout(float(r["connect_timeout_s"]))
    collector = Collector(factories, policy, backend="ray", num_collectors=workers, sync=True,
                          backend_options=options, **kwargs)
    # Ray's first weight sync is lazy: send the current weights before the first batch.
    collector.update_policy_weights_()
    return collector


class WeightChecksum(TensorDictModuleBase):
    """A last policy stage that writes ``out_key`` (float64 ``[*B, 1]``): the sum of every
    parameter of ``module``, as the policy that acted saw them. In a batch from several
    collector workers it shows which weights each worker planned with (on
    ``collector.log_checksum``; the scale-out tests compare it with the learner's)."""

    def __init__(self, module: torch.nn.Module, out_key="policy_checksum"):
        super().__init__()
        self.module, self.out_key = module, out_key
        self.in_keys, self.out_keys = [], [out_key]

    @torch.no_grad()
    def checksum(self) -> float:
        return float(sum(p.detach().double().sum() for p in self.module.parameters()))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = torch.full((*tensordict.batch_size, 1), self.checksum(), dtype=torch.float64)
        tensordict.set(self.out_key, value)
        return tensordict


def label_workers(data: TensorDictBase, workers: int, offset: int) -> TensorDictBase:
    """A batch ``[workers, ...]`` from several collector workers, labelled: ``("collector",
    "worker")`` is the worker of each transition, and ``("collector", "traj_ids")`` becomes
    ``offset + id * workers + worker``. TorchRL's multi-process workers draw their ids from one
    shared counter, but Ray's each count from 0, and a resumed collector starts again at 0:
    this keeps ids unique across workers and across a resume (``offset``: one past the
    largest id before it)."""
    shape = data.batch_size
    w = torch.arange(workers).view(workers, *([1] * (len(shape) - 1))).expand(shape)
    data.set(("collector", "worker"), w.clone())
    tid = data.get(("collector", "traj_ids"))
    data.set(("collector", "traj_ids"), offset + tid * workers + w)
    return data
