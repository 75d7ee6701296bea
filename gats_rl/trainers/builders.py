"""Builders of the loop's parts, one per part a preset describes (the ``utils.py`` of
TorchRL's ``sota-implementations``, shared): :func:`~gats_rl.trainers.loop.build_parts`,
and through it ``gats-rl dqn`` / ``gats-rl gats`` and the example trainers, builds its
parts here. The collectors are in :mod:`gats_rl.trainers.collectors`.

Each GATS builder returns the library object, or None when its config switch is off.
Settings are read as ``cfg[...]``: :func:`gats_rl.schema.validate_config` has written the
schema's default of every key a config lacks.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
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
    "buffer_capacity",
    "evaluate_policy",
    "make_buffer",
    "make_dyna",
    "make_egreedy",
    "make_model_env",
    "make_optimism",
    "make_planner",
    "make_q_prime",
    "make_world_model",
    "pixel_key",
    "sample_batch",
    "update_bonus_network",
    "updates_earned",
]

#: What the policy stages write and the losses recompute: never stored in a replay buffer.
POLICY_OUTPUT_KEYS = ("action_value", "chosen_action_value", "plan_value", "chosen_plan_value", "optimistic_value")


# ------------------------------------------------------------------------- Q, buffer, updates, eval
def make_egreedy(cfg: dict, action_spec, *, eps: float | None = None) -> EGreedyModule:
    """Epsilon-greedy over ``action_spec``, annealed as ``cfg["exploration"]`` says (``eps``: a constant epsilon)."""
    if eps is not None:
        return EGreedyModule(action_spec, eps_init=eps, eps_end=eps, annealing_num_steps=1)
    x = cfg["exploration"]
    return EGreedyModule(action_spec, eps_init=x["eps_init"], eps_end=x["eps_end"],
                         annealing_num_steps=int(x["annealing_frames"]))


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
    return make_replay_buffer(buffer_capacity(cfg), int(b["batch_size"]), storage=b["storage"],
                              scratch_dir=b["scratch_dir"] or scratch_dir, pixel_key=pixel_key(cfg))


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
    env = make_env(cfg, num_envs=int(e["episodes"]), seed=seed)
    eps = float(e["eps"])
    policy = TensorDictSequential(actor, make_egreedy(cfg, env.action_spec, eps=eps)) if eps > 0 else actor
    with set_exploration_type(ExplorationType.RANDOM if eps > 0 else ExplorationType.DETERMINISTIC):
        td = env.rollout(int(e["max_steps"]), policy, break_when_any_done=False, break_when_all_done=True)
    env.close()
    done = td["next", "done"].squeeze(-1)  # [envs, time]
    last = torch.full_like(done[:, 0], done.shape[-1] - 1, dtype=torch.long)
    first_end = torch.where(done.any(-1), done.float().argmax(-1), last)
    return float(td["next", "episode_reward"].squeeze(-1).gather(-1, first_end.unsqueeze(-1)).squeeze(-1).mean())


# ------------------------------------------------------------------------ the GATS parts
def make_world_model(cfg: dict, env):
    """The GDM + critic + RP learner of ``cfg["world_model"]`` when ``planner.model`` is ``gdm``, else None."""
    if cfg["planner"]["model"] != "gdm":
        return None
    from gats_rl.world_model import WorldModelLearner

    wcfg = cfg.get("world_model")
    if not wcfg:
        raise ValueError("planner.model='gdm' needs a 'world_model' config section (see preset gats_pong)")
    return WorldModelLearner(wcfg, num_actions_of(env.action_spec), device=cfg["device"] or "cpu")


def make_model_env(cfg: dict, env, world_model=None):
    """The env the planner searches: the learned GDM + RP (``GATSWorldModelEnv``, when
    ``world_model`` is given) or the exact model (``planner.model: exact``, Goldfish)."""
    if world_model is not None:
        return world_model.make_env(env.action_spec, device=cfg["device"] or "cpu")
    kind = cfg["planner"]["model"]
    if kind != "exact":
        raise ValueError(f"planner.model must be 'exact' or 'gdm', got {kind!r}")
    base = getattr(env, "base_env", env)
    if isinstance(base, GoldfishEnv):
        return TrueModelEnv.from_goldfish(base, device=cfg["device"] or "cpu")
    raise ValueError(
        f"planner.model='exact' needs an env with a known model (goldfish); env.name is {cfg['env']['name']!r}. "
        f"For Atari use planner.model='gdm', the learned GDM + RP world model (preset gats_pong).")


def make_q_prime(cfg: dict, env, q, world_model):
    """Q' (paper appendix): a Q network fit to ``q`` on generated frames, with its Adam; None unless ``q_prime.enabled``."""
    qcfg = cfg.get("q_prime") or {"enabled": False}
    if not qcfg["enabled"]:
        return None
    if world_model is None:
        raise ValueError("q_prime.enabled needs planner.model='gdm': Q' learns on generated frames")
    return QPrimeLearner(make_q_network(cfg, env).to(cfg["device"] or "cpu"), q, world_model.generator,
                         lr=float(qcfg["lr"]), betas=tuple(qcfg["betas"]))


def make_planner(cfg: dict, model_env, leaf_value) -> TreeSearchPolicy:
    """The planner of ``planner.type`` on ``model_env``, leaves bootstrapped by ``leaf_value``:
    ``full``, the depth-``planner.depth`` full tree (it returns its tree when Dyna-Q is on),
    or ``uct``, batched UCT with the ``planner.uct`` settings."""
    p = cfg["planner"]
    gamma = float(cfg["loss"]["gamma"])
    model_dtype = getattr(torch, p["model_dtype"]) if p["model_dtype"] else None
    max_tree_bytes = int(p["max_tree_bytes"])
    dyna = bool((cfg.get("dyna") or {"enabled": False})["enabled"])
    kind = p["type"]
    if kind == "uct":
        if dyna:
            raise ValueError("dyna.enabled needs planner.type=full: Dyna-Q draws its transitions from the full "
                             "tree's levels, which UCT does not build")
        u = p["uct"]
        return UCTSearchPolicy(
            model_env, leaf_value, num_simulations=int(u["num_simulations"]),
            max_depth=int(u["max_depth"]), gamma=gamma, exploration=u["exploration"],
            c=u["c"], prior_temperature=float(u["prior_temperature"]), backup=u["backup"],
            action_rule=u["action_rule"], max_tree_bytes=max_tree_bytes, model_dtype=model_dtype)
    if kind != "full":
        raise ValueError(f"unknown planner.type {kind!r}; choose one of ['full', 'uct']")
    return TreeSearchPolicy(
        model_env, leaf_value, depth=int(p["depth"]), gamma=gamma,
        transposition_key=p["transposition_key"], chunk_size=p["chunk_size"],
        max_tree_bytes=max_tree_bytes, return_tree=dyna and int(p["depth"]) > 0, model_dtype=model_dtype)


def make_dyna(cfg: dict, planner: TreeSearchPolicy):
    """``(DynaQStage, buffer of generated transitions)`` when the planner returns its tree, else ``(None, None)``."""
    if not planner.return_tree:
        return None, None
    dcfg = cfg["dyna"]
    # Frame stacks stored compactly, as in the real buffer (5 frames a transition, not 8).
    generated = make_replay_buffer(int(dcfg["buffer_size"]), int(cfg["buffer"]["batch_size"]),
                                   pixel_key=pixel_key(cfg))
    keys = transition_keys(planner.state_keys)
    name = dcfg["strategy"]
    kwargs = {"keys": keys}
    if name in ("leaves", "random", "geometric"):
        kwargs["num"] = int(dcfg["num"])
    if name == "geometric":
        kwargs["p"] = float(dcfg["p"])
    if name == "eps_greedy_path":
        kwargs["eps"] = float(dcfg["eps"])
    stage = DynaQStage(make_dyna_strategy(name, **kwargs), generated, value_module=planner.value_module, keys=keys,
                       tree_key=planner.tensor_keys.tree)
    return stage, generated


def make_optimism(cfg: dict, env, planner: TreeSearchPolicy, world_model):
    """Wasserstein optimism (paper section 4): ``(bonus, learner of the bonus network C,
    OptimisticAction stage)``, or ``(None, None, None)`` unless ``optimism.enabled``."""
    ocfg = cfg.get("optimism") or {"enabled": False}
    if not ocfg["enabled"]:
        return None, None, None
    if world_model is None:
        raise ValueError("optimism.enabled needs planner.model='gdm': the bonus comes from the GDM critic")
    from gats_rl.models import make_gdm_critic_module, make_gdm_generator_module

    n = planner.num_actions
    bonus = WassersteinBonus(make_gdm_generator_module(n, generator=world_model.generator),
                             make_gdm_critic_module(n, critic=world_model.critic),
                             c=float(ocfg["c"]), w_scale=float(ocfg["w_scale"]))
    c_net = make_q_network(cfg, env).to(cfg["device"] or "cpu")
    # "The same way we learn Q": DQNLoss on the bonus reward (plain DQN, no gradient clipping).
    c_learner = DQNLearner(c_net, env.action_spec, cfg, double_dqn=False, max_grad_norm=None, target_update="hard")
    return bonus, c_learner, OptimisticAction.after(planner, c_net)


def sample_batch(cfg: dict, buffer, dyna: DynaQStage | None = None, generated=None) -> TensorDictBase:
    """A Q-update batch: real transitions, and with Dyna-Q a share ``dyna.generated_fraction`` of generated ones."""
    if dyna is None or generated is None or len(generated) == 0:
        return buffer.sample()
    bs = int(cfg["buffer"]["batch_size"])
    n_gen = int(round(float(cfg["dyna"]["generated_fraction"]) * bs))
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
