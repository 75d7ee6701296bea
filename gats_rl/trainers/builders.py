"""Builders of the DQN and GATS loops, one per part a preset describes (the ``utils.py``
of TorchRL's ``sota-implementations``, shared): :class:`~gats_rl.trainers.dqn.DQNTrainer`,
:class:`~gats_rl.trainers.gats.GATSTrainer` and the example trainers in ``examples/dqn``
and ``examples/gats`` build their parts here, so the three cannot drift apart.

Each GATS builder returns the library object, or None when its config switch is off.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule

from gats_rl.data.replay import make_replay_buffer
from gats_rl.envs import GoldfishEnv, TrueModelEnv
from gats_rl.envs.factory import make_env
from gats_rl.planners import TreeSearchPolicy, UCTSearchPolicy
from gats_rl.planners.dyna import DynaQStage, make_dyna_strategy, transition_keys
from gats_rl.planners.optimism import OptimisticAction, WassersteinBonus, bonus_transitions
from gats_rl.planners.search import num_actions_of
from gats_rl.value import DQNLearner, QPrimeLearner, make_q_network

__all__ = [
    "POLICY_OUTPUT_KEYS",
    "UpdateSchedule",
    "evaluate_policy",
    "make_buffer",
    "make_collector",
    "collector_backend",
    "COLLECTOR_BACKENDS",
    "WeightChecksum",
    "label_workers",
    "make_dyna",
    "make_egreedy",
    "make_model_env",
    "make_optimism",
    "make_planner",
    "make_q_prime",
    "make_world_model",
    "sample_batch",
    "update_bonus_network",
    "updates_earned",
]

#: What the policy stages write and the losses recompute: never stored in a replay buffer.
POLICY_OUTPUT_KEYS = ("action_value", "chosen_action_value", "plan_value", "chosen_plan_value", "optimistic_value")


# ------------------------------------------------------------------------- the DQN loop
def make_egreedy(cfg: dict, action_spec, *, eps: float | None = None) -> EGreedyModule:
    """Epsilon-greedy over ``action_spec``, annealed as ``cfg["exploration"]`` says (``eps``: a constant epsilon)."""
    if eps is not None:
        return EGreedyModule(action_spec, eps_init=eps, eps_end=eps, annealing_num_steps=1)
    x = cfg["exploration"]
    return EGreedyModule(action_spec, eps_init=x["eps_init"], eps_end=x["eps_end"],
                         annealing_num_steps=int(x["annealing_frames"]))


class _EnvFactory:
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
    workers = int(c.get("num_workers", 1) or 1)
    backend = c.get("backend") or ("process" if workers > 1 else "direct")
    if backend not in COLLECTOR_BACKENDS:
        raise ValueError(f"collector.backend must be one of {COLLECTOR_BACKENDS}, got {backend!r}")
    if backend == "direct" and workers != 1:
        raise ValueError(f"collector.backend 'direct' runs one worker in this process, got collector.num_workers="
                         f"{workers}: use backend 'process' or 'ray' for several")
    if backend != "direct" and int(c["frames_per_batch"]) % workers:
        raise ValueError(f"collector.frames_per_batch ({c['frames_per_batch']}) must be a multiple of "
                         f"collector.num_workers ({workers}): each worker collects an equal share of a batch")
    if c.get("pin_workers"):
        if backend == "direct":
            raise ValueError("collector.pin_workers pins each collector worker process to its own cores; backend "
                             "'direct' has no worker processes: use backend 'process' or 'ray', or pin_workers=false")
        if not hasattr(os, "sched_setaffinity"):
            raise ValueError("collector.pin_workers needs os.sched_setaffinity (Linux); set pin_workers=false here")
    atari = (cfg.get("env") or {}).get("atari") or {}
    if backend != "direct" and atari.get("pin_threads") and not c.get("pin_workers"):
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
    r = dict(cfg["collector"].get("ray") or {})
    threads = str(int(cfg["collector"].get("worker_threads", 1) or 1))
    out = {"include_dashboard": bool(r.get("include_dashboard", False)), "ignore_reinit_error": True,
           # Ray's workers get one intra-op thread each unless told otherwise.
           "runtime_env": {"env_vars": {"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}}}
    if r.get("address"):
        out["address"] = r["address"]
    elif r.get("num_cpus"):
        out["num_cpus"] = int(r["num_cpus"])
    return out


def _set_ray_weight_sync_timeout(seconds: float) -> None:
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
    init_random = max(0, int(c.get("init_random_frames") or 0) - frames_done)
    kwargs = dict(frames_per_batch=int(c["frames_per_batch"]), total_frames=int(c["total_frames"]) - frames_done,
                  init_random_frames=init_random or None, device=torch.device(cfg.get("device") or "cpu"),
                  storing_device="cpu",
                  # The policies here need no env transforms (a planner holds its own model env).
                  auto_register_policy_transforms=False)
    if backend == "direct":
        return Collector(env, policy, track_traj_ids=False, return_same_td=reuse_batch, **kwargs)
    seed = int(cfg.get("seed", 0))
    threads = c.get("worker_threads", 1)
    pin = bool(c.get("pin_workers", False))
    factories = [_EnvFactory(cfg, seed + 1000 * (i + 1), threads, index=i if pin else None) for i in range(workers)]
    if backend == "process":
        # (the multi-process collector takes no track_traj_ids: its workers always track them)
        return Collector(factories, policy, backend="process", num_collectors=workers, sync=True, **kwargs)
    r = dict(c.get("ray") or {})
    # RayCollector passes these to the Collector inside each actor, not to itself.
    inner = {"auto_register_policy_transforms": kwargs.pop("auto_register_policy_transforms")}
    if kwargs["init_random_frames"] is None:
        kwargs.pop("init_random_frames")
    options = {"ray_init_config": ray_init_config(cfg), "collector_kwargs": inner,
               "remote_configs": {"num_cpus": float(r.get("num_cpus_per_worker", 1)),
                                  "memory": int(float(r.get("memory_per_worker_gb", 2)) * 2**30)}}
    _set_ray_weight_sync_timeout(float(r.get("connect_timeout_s", 300)))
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


def pixel_key(cfg: dict) -> str | None:
    """The frame-stack key a Nature-CNN Q network reads (stored compactly), or None."""
    return cfg["network"].get("in_key", "pixels") if cfg["network"]["type"] == "nature_cnn" else None


def buffer_capacity(cfg: dict) -> int:
    """``buffer.size``; ``"all"`` keeps every transition of the run (``collector.total_frames``),
    as the authors' Goldfish notebook does."""
    size = cfg["buffer"]["size"]
    return int(cfg["collector"]["total_frames"]) if size == "all" else int(size)


def make_buffer(cfg: dict, scratch_dir: str | Path | None = None):
    """The uniform replay buffer of ``cfg["buffer"]``; frame stacks are stored compactly
    (uint8, 5 frames a transition); ``memmap`` storage lives in ``buffer.scratch_dir``
    (default ``scratch_dir``)."""
    b = cfg["buffer"]
    return make_replay_buffer(buffer_capacity(cfg), int(b["batch_size"]), storage=b.get("storage", "tensor"),
                              scratch_dir=b.get("scratch_dir") or scratch_dir, pixel_key=pixel_key(cfg))


def updates_earned(credit: float, frames: int, new: int, every: float, start: int = 0) -> tuple[int, float]:
    """``(steps, credit)``: gradient steps earned by the ``new`` frames that brought the
    count to ``frames``, one per ``every`` frames counted past ``start`` (a batch may
    straddle it), fractions carried over in ``credit``."""
    credit += max(0, frames - max(frames - new, int(start))) / float(every)
    steps = int(credit)
    return steps, credit - steps


class UpdateSchedule:
    """:func:`updates_earned` with its credit kept: ``schedule(frames, new) -> steps``."""

    def __init__(self, every: float, start: int = 0):
        self.every, self.start, self.credit = float(every), int(start), 0.0

    def __call__(self, frames: int, new: int) -> int:
        steps, self.credit = updates_earned(self.credit, frames, new, self.every, self.start)
        return steps


@torch.no_grad()
def evaluate_policy(cfg: dict, actor, seed: int) -> float:
    """Mean return of the first episode of each of ``eval.episodes`` envs under ``actor``
    (epsilon ``eval.eps``, at most ``eval.max_steps`` steps; an unfinished one counts as it stands)."""
    e = cfg["eval"]
    env = make_env(cfg, num_envs=int(e.get("episodes", 5)), seed=seed)
    eps = float(e.get("eps", 0.0))
    policy = TensorDictSequential(actor, make_egreedy(cfg, env.action_spec, eps=eps)) if eps > 0 else actor
    with set_exploration_type(ExplorationType.RANDOM if eps > 0 else ExplorationType.DETERMINISTIC):
        td = env.rollout(int(e.get("max_steps", 10_000)), policy, break_when_any_done=False, break_when_all_done=True)
    env.close()
    done = td["next", "done"].squeeze(-1)  # [envs, time]
    last = torch.full_like(done[:, 0], done.shape[-1] - 1, dtype=torch.long)
    first_end = torch.where(done.any(-1), done.float().argmax(-1), last)
    return float(td["next", "episode_reward"].squeeze(-1).gather(-1, first_end.unsqueeze(-1)).squeeze(-1).mean())


# ------------------------------------------------------------------------ the GATS parts
def make_world_model(cfg: dict, env):
    """The GDM + critic + RP learner of ``cfg["world_model"]`` when ``planner.model`` is ``gdm``, else None."""
    if cfg["planner"].get("model", "exact") != "gdm":
        return None
    from gats_rl.world_model import WorldModelLearner

    wcfg = cfg.get("world_model")
    if not wcfg:
        raise ValueError("planner.model='gdm' needs a 'world_model' config section (see preset gats_pong)")
    return WorldModelLearner(wcfg, num_actions_of(env.action_spec), device=cfg.get("device") or "cpu")


def make_model_env(cfg: dict, env, world_model=None):
    """The env the planner searches: the learned GDM + RP (``GATSWorldModelEnv``, when
    ``world_model`` is given) or the exact model (``planner.model: exact``, Goldfish)."""
    if world_model is not None:
        return world_model.make_env(env.action_spec, device=cfg.get("device") or "cpu")
    kind = cfg["planner"].get("model", "exact")
    if kind != "exact":
        raise ValueError(f"planner.model must be 'exact' or 'gdm', got {kind!r}")
    base = getattr(env, "base_env", env)
    if isinstance(base, GoldfishEnv):
        return TrueModelEnv.from_goldfish(base, device=cfg.get("device") or "cpu")
    raise ValueError(
        f"planner.model='exact' needs an env with a known model (goldfish); env.name is {cfg['env']['name']!r}. "
        f"For Atari use planner.model='gdm', the learned GDM + RP world model (preset gats_pong).")


def make_q_prime(cfg: dict, env, q, world_model):
    """Q' (paper appendix): a Q network fit to ``q`` on generated frames, with its Adam; None unless ``q_prime.enabled``."""
    qcfg = cfg.get("q_prime") or {}
    if not qcfg.get("enabled", False):
        return None
    if world_model is None:
        raise ValueError("q_prime.enabled needs planner.model='gdm': Q' learns on generated frames")
    return QPrimeLearner(make_q_network(cfg, env).to(cfg.get("device") or "cpu"), q, world_model.generator,
                         lr=float(qcfg.get("lr", 1e-4)), betas=tuple(qcfg.get("betas", (0.5, 0.999))))


def make_planner(cfg: dict, model_env, leaf_value) -> TreeSearchPolicy:
    """The planner of ``planner.type`` on ``model_env``, leaves bootstrapped by ``leaf_value``:
    ``full``, the depth-``planner.depth`` full tree (it returns its tree when Dyna-Q is on),
    or ``uct``, batched UCT with the ``planner.uct`` settings."""
    p = cfg["planner"]
    gamma = float(cfg["loss"]["gamma"])
    model_dtype = getattr(torch, p["model_dtype"]) if p.get("model_dtype") else None
    max_tree_bytes = int(p.get("max_tree_bytes", 2**30))
    dyna = bool((cfg.get("dyna") or {}).get("enabled", False))
    kind = p.get("type", "full")
    if kind == "uct":
        if dyna:
            raise ValueError("dyna.enabled needs planner.type=full: Dyna-Q draws its transitions from the full "
                             "tree's levels, which UCT does not build")
        u = p.get("uct") or {}
        return UCTSearchPolicy(
            model_env, leaf_value, num_simulations=int(u.get("num_simulations", 20)),
            max_depth=int(u.get("max_depth", 10)), gamma=gamma, exploration=u.get("exploration", "puct"),
            c=u.get("c"), prior_temperature=float(u.get("prior_temperature", 1.0)), backup=u.get("backup", "max"),
            action_rule=u.get("action_rule", "max_value"), max_tree_bytes=max_tree_bytes, model_dtype=model_dtype)
    if kind != "full":
        raise ValueError(f"unknown planner.type {kind!r}; choose one of ['full', 'uct']")
    return TreeSearchPolicy(
        model_env, leaf_value, depth=int(p["depth"]), gamma=gamma,
        transposition_key=p.get("transposition_key"), chunk_size=p.get("chunk_size"),
        max_tree_bytes=max_tree_bytes, return_tree=dyna and int(p["depth"]) > 0, model_dtype=model_dtype)


def make_dyna(cfg: dict, planner: TreeSearchPolicy):
    """``(DynaQStage, buffer of generated transitions)`` when the planner returns its tree, else ``(None, None)``."""
    if not planner.return_tree:
        return None, None
    dcfg = cfg["dyna"]
    # Frame stacks stored compactly, as in the real buffer (5 frames a transition, not 8).
    generated = make_replay_buffer(int(dcfg.get("buffer_size", 100_000)), int(cfg["buffer"]["batch_size"]),
                                   pixel_key=pixel_key(cfg))
    keys = transition_keys(planner.state_keys)
    name = dcfg.get("strategy", "leaves")
    kwargs = {"keys": keys}
    if name in ("leaves", "random", "geometric"):
        kwargs["num"] = int(dcfg.get("num", 4))
    if name == "geometric":
        kwargs["p"] = float(dcfg.get("p", 0.5))
    if name == "eps_greedy_path":
        kwargs["eps"] = float(dcfg.get("eps", 0.1))
    stage = DynaQStage(make_dyna_strategy(name, **kwargs), generated, value_module=planner.value_module, keys=keys,
                       tree_key=planner.tensor_keys.tree)
    return stage, generated


def make_optimism(cfg: dict, env, planner: TreeSearchPolicy, world_model):
    """Wasserstein optimism (paper section 4): ``(bonus, learner of the bonus network C,
    OptimisticAction stage)``, or ``(None, None, None)`` unless ``optimism.enabled``."""
    ocfg = cfg.get("optimism") or {}
    if not ocfg.get("enabled", False):
        return None, None, None
    if world_model is None:
        raise ValueError("optimism.enabled needs planner.model='gdm': the bonus comes from the GDM critic")
    from gats_rl.models import make_gdm_critic_module, make_gdm_generator_module

    n = planner.num_actions
    bonus = WassersteinBonus(make_gdm_generator_module(n, generator=world_model.generator),
                             make_gdm_critic_module(n, critic=world_model.critic),
                             c=float(ocfg.get("c", 1.0)), w_scale=float(ocfg.get("w_scale", 1.0)))
    c_net = make_q_network(cfg, env).to(cfg.get("device") or "cpu")
    # "The same way we learn Q": DQNLoss on the bonus reward (plain DQN, no gradient clipping).
    c_learner = DQNLearner(c_net, env.action_spec, cfg, double_dqn=False, max_grad_norm=None, target_update="hard")
    return bonus, c_learner, OptimisticAction.after(planner, c_net)


def sample_batch(cfg: dict, buffer, dyna: DynaQStage | None = None, generated=None) -> TensorDictBase:
    """A Q-update batch: real transitions, and with Dyna-Q a share ``dyna.generated_fraction`` of generated ones."""
    if dyna is None or generated is None or len(generated) == 0:
        return buffer.sample()
    bs = int(cfg["buffer"]["batch_size"])
    n_gen = int(round(float(cfg["dyna"].get("generated_fraction", 0.5)) * bs))
    with warnings.catch_warnings():  # fewer than the buffers' default batch size, on purpose
        warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
        real = buffer.sample(bs - n_gen).select(*dyna.keys)
        fake = generated.sample(n_gen).select(*dyna.keys)
    return torch.cat([real, fake], 0)


def update_bonus_network(bonus: WassersteinBonus, c_learner: DQNLearner, batch: TensorDictBase) -> torch.Tensor:
    """One DQN step of the bonus network C on ``batch`` with its reward swapped for the Wasserstein bonus."""
    keys = [bonus.pixels_key, "action", ("next", bonus.pixels_key)]
    with torch.no_grad():
        reward = bonus(batch.select(*keys).clone()).get(bonus.bonus_key)
    return c_learner.update(bonus_transitions(batch, reward))
