"""Envs from a preset's ``env`` section: what the trainers and examples build."""

from __future__ import annotations

from torchrl.envs import EnvBase, RewardSum, TransformedEnv

from gats_rl.envs.atari import make_atari_env
from gats_rl.envs.goldfish import GoldfishEnv, GoldfishLayout

__all__ = ["make_env", "goldfish_layout", "goldfish_env"]


def goldfish_layout(gcfg: dict, gamma: float) -> GoldfishLayout:
    """The :class:`GoldfishLayout` of an ``env.goldfish`` section (YAML lists -> tuples;
    ``observation`` belongs to the env, see :func:`goldfish_env`)."""
    g = dict(gcfg or {})
    g.pop("observation", None)
    for key in ("start", "bucket", "action_order"):
        if g.get(key) is not None:
            g[key] = tuple(g[key])
    if g.get("sharks") is not None:
        g["sharks"] = tuple(tuple(s) for s in g["sharks"])
    g.setdefault("gamma", gamma)
    return GoldfishLayout(**g)


def goldfish_env(gcfg: dict, gamma: float, **kwargs) -> GoldfishEnv:
    """The :class:`GoldfishEnv` of an ``env.goldfish`` section (its layout and observation form)."""
    observation = (gcfg or {}).get("observation") or "unit"
    return GoldfishEnv(goldfish_layout(gcfg, gamma), observation=observation, **kwargs)


def make_env(cfg: dict, *, num_envs: int | None = None, seed: int | None = None) -> EnvBase:
    """The env named by ``cfg["env"]``, with an ``"episode_reward"`` entry for logging."""
    ecfg = cfg["env"]
    name = ecfg["name"]
    n = int(num_envs if num_envs is not None else ecfg.get("num_envs", 1))
    if name == "goldfish":
        env = goldfish_env(ecfg.get("goldfish"), cfg["loss"]["gamma"], batch_size=[n],
                           action_encoding=ecfg.get("action_encoding", "categorical"))
        env = TransformedEnv(env, RewardSum())
    else:
        atari = dict(ecfg.get("atari") or {})
        env = make_atari_env(name, num_envs=n, **atari)
    if seed is not None:
        env.set_seed(seed)
    return env
