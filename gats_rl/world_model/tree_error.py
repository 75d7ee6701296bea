"""Proposition 1 measured on Atari: the planner's depth-``H`` tree expanded on the GDM + RP
and on the real emulator (:class:`~gats_rl.envs.AtariTrueModelEnv`) from the same real
states, with the same Q at the leaves (``gats-rl gdm tree-error``).

The paper bounds the planner's error (its Proposition 1, e_Q = 0 when both trees use the
same Q) by

    |Xi_GDM(x, a) - Xi_true(x, a)| <= (1 - g^H + H g^H (1 - g)) / (1 - g)^2 * e_T
                                      + (1 - g^H) / (1 - g) * e_R,

with ``e_T`` a bound on ``sum_x' |T(x'|x, a) - T_GDM(x'|x, a)|`` and ``e_R`` on
``sum_a |r(x, a) - r_RP(x, a)|``. Here both are read along the tree, where the planner
uses the model: each node of the GDM's tree is compared with the true tree's node at
the same action path (the GDM rolled out on its own frames, as the planner rolls it).
Atari's transitions are deterministic, so for one sampled GDM frame ``e_T`` is 2 where
the frame differs from the true one and 0 where it is exact; the frame errors (L1, L2,
exact share) say how far it is.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDictBase

from gats_rl.checkpoint import atomic_write_text
from gats_rl.planners import TreeSearchPolicy

__all__ = ["proposition1_model_term", "tree_model_errors", "play_roots", "measure_tree_errors",
           "tree_error_table"]


def proposition1_model_term(depth: int, gamma: float, e_t: float, e_r: float) -> float:
    """The model part of Proposition 1's bound (its e_Q term is 0 with one Q for both trees)."""
    h, g = int(depth), float(gamma)
    return (1 - g**h + h * g**h * (1 - g)) / (1 - g) ** 2 * e_t + (1 - g**h) / (1 - g) * e_r


def _paths(levels: list[TensorDictBase], num_actions: int) -> list[torch.Tensor]:
    """Each transition row's action path, as one int64 per row: root * A^h + a_1 A^(h-1) + ... + a_h
    (a row ``j * A + a`` of a level is node ``j``'s action ``a``; ``"child"`` indexes the next level)."""
    out, node_path = [], None
    for lvl in levels:
        parent = lvl.get("parent").reshape(-1)
        action = torch.arange(parent.numel()) % num_actions
        path = (parent if node_path is None else node_path[parent]) * num_actions + action
        out.append(path)
        child = lvl.get("child").reshape(-1)
        kept = child >= 0
        node_path = torch.full((int(child.max()) + 1 if kept.any() else 0,), -1, dtype=torch.int64)
        node_path[child[kept]] = path[kept]
    return out


@torch.no_grad()
def tree_model_errors(model_env, true_env, value_module, roots: TensorDictBase, *, depth: int, gamma: float,
                      pixels_key: str = "pixels", chunk_size: int | None = 512, roots_per_tree: int | None = 50) -> dict:
    """The depth-``depth`` tree from every root of ``roots`` (``[B]``, with the keys both envs
    read) on ``model_env`` and on ``true_env``, leaves bootstrapped by ``value_module``.

    Returns ``{"depth", "roots", "xi_abs_error": {"mean", "max"}, "same_action",
    "levels": [...], "e_t", "e_r", "bound"}``. Per level ``h = 1..depth`` (the transitions
    at depth ``h``, on the action paths both trees expand): ``frame_l1``/``frame_l2`` (the
    newest frame, pixels in [0, 1]), ``exact_frames`` (share of frames equal to the true
    one), ``reward_abs_error``, ``reward_accuracy``, ``e_r_mean``/``e_r_max`` (per node,
    ``sum_a |r - r_hat|``), ``terminal_mismatch``; a level no path reaches in both trees
    (every root's game over before it) has ``transitions`` 0 and ``None`` for the rest.
    ``e_t`` and ``e_r`` are the largest over the tree, ``bound``
    :func:`proposition1_model_term` of them.

    ``roots_per_tree``: the roots searched together (``None``: all). Both trees hold every
    node's frame stacks (``A + ... + A^depth`` nodes per root, 56 KB each at 4 x 84 x 84:
    about 0.7 GB per tree for 50 roots at depth 3 with 6 actions), so the roots go in groups
    and only each transition's errors are kept; the result does not depend on the grouping
    for a model without noise (a noisy GDM draws its noise per group: another grouping, other
    draws)."""
    n_roots = int(roots.batch_size[0])
    if n_roots == 0:
        raise ValueError("tree_model_errors needs at least one root, got roots of batch [0]")
    group = n_roots if roots_per_tree is None else int(roots_per_tree)
    if group < 1:
        raise ValueError(f"roots_per_tree must be >= 1 or None, got {roots_per_tree}")
    parts = [_tree_pair_errors(model_env, true_env, value_module, roots[i:i + group], depth=depth, gamma=gamma,
                               pixels_key=pixels_key, chunk_size=chunk_size) for i in range(0, n_roots, group)]
    levels, e_t, e_r = [], 0.0, 0.0
    for h in range(depth):
        lv = {k: torch.cat([p["levels"][h][k] for p in parts]) for k in parts[0]["levels"][h]}
        n = int(lv["l1"].numel())
        row = {"depth": h + 1, "transitions": n}
        if n == 0:
            row.update(dict.fromkeys(("frame_l1", "frame_l2", "exact_frames", "reward_abs_error", "reward_accuracy",
                                      "e_r_mean", "e_r_max", "terminal_mismatch")))
        else:
            row.update({
                "frame_l1": float(lv["l1"].mean()), "frame_l2": float(lv["l2"].mean()),
                "exact_frames": float(lv["exact"].float().mean()),
                "reward_abs_error": float(lv["r_err"].mean()), "reward_accuracy": float((lv["r_err"] == 0).float().mean()),
                "e_r_mean": float(lv["e_r_node"].mean()), "e_r_max": float(lv["e_r_node"].max()),
                "terminal_mismatch": int(lv["term_mismatch"].sum()),
            })
            e_t = max(e_t, 0.0 if bool(lv["exact"].all()) else 2.0)
            e_r = max(e_r, row["e_r_max"])
        levels.append(row)
    xi_m, xi_t = torch.cat([p["xi_model"] for p in parts]), torch.cat([p["xi_true"] for p in parts])
    err = (xi_m - xi_t).abs()
    return {
        "depth": int(depth), "roots": n_roots, "gamma": float(gamma),
        "xi_abs_error": {"mean": float(err.mean()), "max": float(err.max())},
        "same_action": float((xi_m.argmax(-1) == xi_t.argmax(-1)).float().mean()),
        "levels": levels, "e_t": e_t, "e_r": e_r, "bound": proposition1_model_term(depth, gamma, e_t, e_r),
    }


def _tree_pair_errors(model_env, true_env, value_module, roots: TensorDictBase, *, depth: int, gamma: float,
                      pixels_key: str, chunk_size: int | None) -> dict:
    """Both trees from ``roots``; per level the errors of each transition on the action paths
    both expand (``l1``, ``l2``, ``exact``, ``r_err``, ``term_mismatch``: one per transition;
    ``e_r_node``: one per expanded node), and both trees' root values ``xi_model``/``xi_true``."""
    trees = {}
    for name, env in (("model", model_env), ("true", true_env)):
        planner = TreeSearchPolicy(env, value_module, depth=depth, gamma=gamma, return_tree=True, chunk_size=chunk_size)
        out = planner(roots.clone())
        trees[name] = (out.get("plan_value"), out.get_non_tensor("search_tree"))
    n_actions = trees["true"][0].shape[-1]
    paths = {k: _paths(v[1], n_actions) for k, v in trees.items()}
    levels = []
    for h in range(depth):
        if h >= min(len(paths["model"]), len(paths["true"])):
            # (a tree stops below the last level with a live node: every root's game is over)
            empty = torch.zeros(0)
            levels.append({"l1": empty, "l2": empty, "exact": empty.bool(), "r_err": empty, "e_r_node": empty,
                           "term_mismatch": empty.bool()})
            continue
        common, im, it = _match(paths["model"][h], paths["true"][h])
        lm, lt = trees["model"][1][h][im], trees["true"][1][h][it]
        fm = lm.get(("next", pixels_key))[..., -1, :, :].float() / 255.0
        ft = lt.get(("next", pixels_key))[..., -1, :, :].float() / 255.0
        diff = (fm - ft).flatten(1)
        r_err = (lm.get(("next", "reward")).reshape(-1) - lt.get(("next", "reward")).reshape(-1)).abs()
        # e_R per node: its A transitions (paths p * A + a share p = path // A)
        _, node_idx = torch.unique(common // n_actions, return_inverse=True)
        per_node = torch.zeros(int(node_idx.max()) + 1 if node_idx.numel() else 0).index_add_(0, node_idx, r_err)
        levels.append({
            "l1": diff.abs().mean(-1), "l2": diff.pow(2).mean(-1), "exact": (diff == 0).all(-1), "r_err": r_err,
            "e_r_node": per_node,
            "term_mismatch": lm.get(("next", "terminated")).reshape(-1) != lt.get(("next", "terminated")).reshape(-1),
        })
    return {"levels": levels, "xi_model": trees["model"][0], "xi_true": trees["true"][0]}


def _match(a: torch.Tensor, b: torch.Tensor):
    """The values in both ``a`` and ``b`` (each without repeats), sorted, and their positions in each."""
    sa, ia = a.sort()
    sb, ib = b.sort()
    in_b, in_a = torch.isin(sa, sb), torch.isin(sb, sa)
    return sa[in_b], ia[in_b], ib[in_a]


def play_roots(env, actor, num_roots: int, *, every: int = 8, skip: int = 50) -> TensorDictBase:
    """``num_roots`` real states, ``[N]`` with ``"pixels"`` and ``"ale_state"``: ``env`` (one
    game, ``ale_state=True``) played by ``actor`` (a tensordict module writing ``"action"``),
    one state kept every ``every`` steps after the first ``skip`` of each episode."""
    if int(num_roots) < 1:
        raise ValueError(f"the number of roots must be >= 1, got {num_roots}")
    if "ale_state" not in env.observation_spec.keys():
        raise ValueError("play_roots needs an AtariEnv built with ale_state=True (the roots' emulator states)")
    td, kept, t = env.reset(), [], 0
    while len(kept) < num_roots:
        if t >= skip and (t - skip) % every == 0:
            kept.append(td.select("pixels", "ale_state").clone())
        td = actor(td)
        td = env.step(td)
        t += 1
        if td.get(("next", "done")).any():
            td, t = env.reset(), 0
        else:
            td = td.get("next")
    return torch.cat(kept)


def measure_tree_errors(run_dir: str | Path, *, depths=(1, 2, 3), states: int = 200, dqn: str | Path | None = None,
                        gamma: float = 0.99, seed: int = 1000, every: int = 8, out_dir: str | Path | None = None,
                        progress: bool = True) -> dict:
    """:func:`tree_model_errors` of a ``gats-rl gdm train`` run's GDM + RP against the real
    game, at each depth of ``depths``, from ``states`` real states played by the Pong
    tracker (another game: uniform random actions) on a seed the training data did not
    use. Q: the greedy network of the DQN run ``dqn``, else a Nature CNN initialised
    with ``torch.manual_seed(seed)`` (any fixed Q serves the bound; it is named in the
    output). Writes ``out_dir`` (default ``run_dir/tree_error``) ``/tree_error.json`` and
    ``tree_error.md``; returns the JSON dict."""
    from torchrl.envs.utils import RandomPolicy
    from tqdm.auto import tqdm

    from gats_rl.checkpoint import portable_paths
    from gats_rl.envs import AtariTrueModelEnv, make_atari_env
    from gats_rl.models import make_nature_q_network
    from gats_rl.value.dqn import load_dqn_policy
    from gats_rl.world_model.learner import load_world_model, world_model_env

    depths = [int(d) for d in depths]
    if not depths or min(depths) < 1:
        raise ValueError(f"--depths must be >= 1, got {depths}")
    gen, _, rp, state = load_world_model(run_dir)
    data = state["data"]
    game = data.get("game", "Pong")
    env = make_atari_env(game, mode=data.get("mode"), difficulty=data.get("difficulty"),
                         action_set=list(data["action_names"]), backend="ale", ale_state=True)
    env.set_seed(int(seed))
    torch.manual_seed(int(seed))
    if str(game).lower() == "pong":
        from gats_rl.envs.pong_objects import PongTracker

        names = list(env.action_names)
        actor = PongTracker(len(names), eps=0.1, up=names.index("RIGHT"), down=names.index("LEFT"),
                            stay=names.index("NOOP"), seed=int(seed))
        roots_from = "the Pong tracker (eps 0.1)"
    else:
        actor, roots_from = RandomPolicy(env.action_spec), "uniform random actions"
    if dqn is not None:
        q, _ = load_dqn_policy(dqn, env)
        q_name = f"the greedy Q of {Path(dqn).name}"
    else:
        q = make_nature_q_network(env.action_spec)
        q_name = f"a Nature CNN at its initialisation, torch.manual_seed({seed})"
    roots = play_roots(env, actor, int(states), every=int(every))
    model_env = world_model_env(gen, rp, env.action_spec)
    true_env = AtariTrueModelEnv.from_env(env)
    results = []
    for d in tqdm(depths, desc="tree error", disable=not progress):
        torch.manual_seed(int(seed) + d)  # (the GDM's noise)
        results.append(tree_model_errors(model_env, true_env, q, roots, depth=d, gamma=float(gamma)))
    out = {"run_dir": str(run_dir), "dqn": None if dqn is None else str(dqn), "game": game, "mode": data.get("mode"), "difficulty": data.get("difficulty"),
           "states": int(states), "every": int(every), "roots_from": roots_from, "seed": int(seed), "q": q_name,
           "depths": results}
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir) / "tree_error"
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "tree_error.json", json.dumps(portable_paths(out, out_dir, ("run_dir", "dqn")), indent=2))
    atomic_write_text(out_dir / "tree_error.md", tree_error_table(out))
    env.close()
    return out


def tree_error_table(result: dict) -> str:
    """A markdown table of :func:`measure_tree_errors`' result: per tree depth H, the errors
    along the tree (per level h), Xi's error and Proposition 1's model term."""
    lines = [f"Tree from {result['states']} real states ({result['roots_from']}), Q: {result['q']}.", "",
             "| H | level h | transitions | frame L1 | frame L2 | exact frames | reward abs err | reward acc | "
             "e_R per node mean / max | terminal mismatch |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["depths"]:
        for lv in r["levels"]:
            if not lv["transitions"]:  # (every root's game over before this level)
                lines.append(f"| {r['depth']} | {lv['depth']} | 0 | — | — | — | — | — | — | — |")
                continue
            lines.append(f"| {r['depth']} | {lv['depth']} | {lv['transitions']} | {lv['frame_l1']:.4f} | "
                         f"{lv['frame_l2']:.5f} | {lv['exact_frames']:.3f} | {lv['reward_abs_error']:.4f} | "
                         f"{lv['reward_accuracy']:.4f} | {lv['e_r_mean']:.3f} / {lv['e_r_max']:.3f} | "
                         f"{lv['terminal_mismatch']} |")
    lines += ["", "| H | abs(Xi_GDM - Xi_true) mean | max | same first action | e_T | e_R | "
              "Proposition 1's model term |", "|---|---|---|---|---|---|---|"]
    for r in result["depths"]:
        bound = r["bound"]
        lines.append(f"| {r['depth']} | {r['xi_abs_error']['mean']:.4f} | {r['xi_abs_error']['max']:.4f} | "
                     f"{r['same_action']:.3f} | {r['e_t']:g} | {r['e_r']:g} | "
                     f"{bound:.4g} |")
    return "\n".join(lines) + "\n"
