"""Depth-limited full-tree search on a TorchRL model-based env (the GATS planner).

For a root state ``x`` and a first action ``a`` the planner computes

    Xi(x, a) = max over a_1..a_{H-1} of  sum_{h<H} gamma^h r_h  +  gamma^H max_a' Q(x_H, a')

where ``r_h`` and ``x_h`` come from the model env and ``Q`` from a value module.
A node whose transition terminates stops there: nothing after it is added and it
is not bootstrapped. Depth 0 is greedy Q.

How it is computed (the design the planner issue asks for):

* Level-wise: level ``d`` holds every live node at depth ``d``; all of them are
  expanded by all ``A`` actions in ONE batched ``model_env.step`` (optionally in
  chunks of ``chunk_size`` nodes, since large batches of a conv net can be slower per
  sample). Shared prefixes are computed once: a node is stepped once, not once per
  leaf below it as in ``A^H`` independent rollouts.
* Terminated children are pruned: they are never expanded.
* Values are backed up from the leaves: ``V_H = max_a Q(x_H, a)`` and
  ``V_d(n) = max_a [r(n, a) + gamma * (1 - term(n, a)) * V_{d+1}(child(n, a))]``;
  ``Xi`` is the same bracket at the root, before the max. This equals the sum over
  paths above because the tree is deterministic.
* Transposition merge (opt-in, ``transposition_key``): children of a level with
  the same value of that key (e.g. the Goldfish ``"position"``) are one node. The
  value of a node depends only on its state and depth, so merging is exact, and a
  depth-10 tree over 4 actions has at most ``|S|`` nodes per level instead of 4^10.

The functional core is :func:`tree_search` (``mctx``-style: root, model, value
function and settings in; a result out), in phases: per level :func:`bootstrap_leaves`
and :func:`expand_level` (which merges transpositions with :func:`merge_transpositions`),
then :func:`back_up`. Its settings are one :class:`TreeSearchSettings`, bound once;
:class:`TreeSearchPolicy` is the ``TensorDictModule`` wrapper used as a TorchRL policy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from gats_rl.conversions import decode_actions, encode_actions, num_actions_of

__all__ = ["TreeSearchResult", "TreeSearchSettings", "tree_search", "bootstrap_leaves", "expand_level",
           "merge_transpositions", "back_up", "encode_actions", "decode_actions", "planning_state_keys", "tree_size",
           "num_actions_of", "unique_rows"]


def planning_state_keys(model_env: EnvBase, value_module: TensorDictModuleBase | None = None) -> list:
    """The keys a planner carries from node to node.

    They are what ``model_env.step`` reads besides the action (its ``full_state_spec``,
    TorchRL's name for those inputs; the observation keys when the env declares no state
    spec), followed by whatever else ``value_module`` reads at the leaves. Raises a
    ``ValueError`` naming both sides when the value module reads a key the model env
    neither reads nor writes."""
    state = list(model_env.full_state_spec.keys(True, True))
    observed = list(model_env.full_observation_spec.keys(True, True))
    keys = state or observed
    if value_module is not None:
        missing = [k for k in value_module.in_keys if k not in keys and k not in observed]
        if missing:
            raise ValueError(
                f"the value module reads {missing}, which the model env {type(model_env).__name__} does not provide: "
                f"its state keys are {state}, its observation keys {observed}. Rename the value module's keys or "
                f"the env's (e.g. TreeSearchPolicy(..., state_keys=...)), or wrap the value module."
            )
        keys += [k for k in value_module.in_keys if k not in keys]
    return keys


def check_root_keys(root: TensorDictBase, state_keys: Sequence) -> None:
    """Raises a ``KeyError`` naming the planning state keys ``root`` lacks, and those it has."""
    missing = [k for k in state_keys if k not in root.keys(True, True)]
    if missing:
        raise KeyError(
            f"the root tensordict lacks the model env's state keys {missing}; it has {list(root.keys(True, True))}"
        )


def tree_size(batch: int, num_actions: int, depth: int) -> int:
    """Number of model steps of a full tree: ``B * (A + A^2 + ... + A^H)``."""
    return batch * sum(num_actions**d for d in range(1, depth + 1))


@dataclass
class TreeSearchResult:
    """``values``: ``Xi(x, a)`` ``[B, A]``; ``action``: their argmax ``[B]``;
    ``levels``: when asked for, one transition tensordict per depth (the model's
    step output, with ``"parent"``, the index of the expanded node in this level
    (node ``j``'s transitions are rows ``j*A .. j*A+A-1``; the root level's nodes are
    the ``B`` roots), ``"child"``, the index of the reached node in the next level
    (``-1``: terminal, not expanded), and ``"node_value"``, the backed-up value of the child node or ``0`` when
    terminal); ``nodes_per_level``: how many nodes each level stepped."""

    values: torch.Tensor
    action: torch.Tensor
    nodes_per_level: list[int]
    levels: list[TensorDictBase] | None = None


def unique_rows(key: torch.Tensor) -> tuple[int, torch.Tensor]:
    """Number of distinct rows of ``key`` ``[N, D]`` and each row's group index.

    Integer rows are folded into one int64 by mixed radix first: a 1-d ``unique`` is
    about 10x faster than ``unique(dim=0)``, which sorts rows lexicographically."""
    if key.numel() and not torch.is_floating_point(key) and key.dtype != torch.bool:
        lo = key.amin(0)
        span = (key.amax(0) - lo + 1).tolist()
        if math.prod(span) < 2**62:
            flat = torch.zeros(key.shape[0], dtype=torch.int64, device=key.device)
            shifted = (key - lo).to(torch.int64)
            for d, n in enumerate(span):
                flat = flat * n + shifted[:, d]
            uniq, inverse = torch.unique(flat, return_inverse=True)
            return uniq.numel(), inverse
    uniq, inverse = torch.unique(key, dim=0, return_inverse=True)
    return uniq.shape[0], inverse


def _chunked(fn, td: TensorDictBase, chunk_size: int | None) -> TensorDictBase:
    n = td.shape[0]
    if not chunk_size or n <= chunk_size:
        return fn(td)
    return torch.cat([fn(td[i : i + chunk_size]) for i in range(0, n, chunk_size)], 0)


@dataclass(frozen=True)
class TreeSearchSettings:
    """The full tree's settings, bound once (``mctx``'s style): :func:`tree_search` takes
    them, :class:`~gats_rl.planners.policy.TreeSearchPolicy` builds them once and passes
    them at every call.

    Args:
        gamma: discount.
        state_keys: the keys that make a node's state (default:
            :func:`planning_state_keys` of the model env and the value module).
        value_key: what the value module writes (``[N, A]``).
        transposition_key: merge the nodes of a level that share this key's value (a
            list of keys of one dtype: their concatenation).
        chunk_size: step at most this many nodes per ``model_env.step`` call.
        max_tree_bytes: raise before expanding a tree whose deepest level would hold
            more than this many bytes of node state.
        return_levels: keep each level's transitions (for Dyna-Q).
        model_dtype: run the model env's networks under ``torch.autocast`` with this
            dtype (e.g. ``torch.bfloat16``: 2-3x faster GDM on recent CPUs and GPUs).
    """

    gamma: float
    state_keys: tuple | None = None
    value_key: object = "action_value"
    transposition_key: object = None
    chunk_size: int | None = None
    max_tree_bytes: int = 4 * 2**30
    return_levels: bool = False
    model_dtype: torch.dtype | None = None

    def __post_init__(self):
        if self.state_keys is not None:
            object.__setattr__(self, "state_keys", tuple(self.state_keys))


@dataclass
class _Tree:
    """One search in progress: what the phases share (the model, the value module, the
    settings, and per level what the back-up needs)."""

    model_env: EnvBase
    value_module: TensorDictModuleBase
    settings: TreeSearchSettings
    state_keys: list
    device: torch.device
    action_spec: object
    num_actions: int
    uniform: bool  # every root has the same depth
    levels: list = field(default_factory=list)  # per depth: leaves, expanded nodes, rewards, terminals, children
    transitions: list = field(default_factory=list)  # per depth, with return_levels
    counts: list = field(default_factory=list)  # nodes stepped per depth


def tree_search(
    root: TensorDictBase,
    model_env: EnvBase,
    value_module: TensorDictModuleBase,
    *,
    depth: int | torch.Tensor,
    settings: TreeSearchSettings | None = None,
    **kwargs,
) -> TreeSearchResult:
    """Expands the full depth-``depth`` tree below each root and returns ``Xi``: for each
    level, :func:`bootstrap_leaves` then :func:`expand_level` (with
    :func:`merge_transpositions`); then :func:`back_up` from the deepest level.

    Args:
        root: tensordict of batch ``[B]`` holding the model env's state keys.
        model_env: a batch-unlocked env (e.g. ``TrueModelEnv``, a GDM world-model env).
        value_module: writes ``settings.value_key`` (``[N, A]``) from the state keys.
        depth: the tree depth, or one depth per root (int64 ``[B]``): roots of
            different depths share the levels they have in common, so agents of several
            depths can plan in one search.
        settings: a :class:`TreeSearchSettings`; or its fields as keywords
            (``gamma=0.9, transposition_key="position"``).
    """
    if settings is not None and kwargs:
        raise TypeError(f"tree_search takes settings= or its fields as keywords, not both (got {sorted(kwargs)})")
    settings = settings if settings is not None else TreeSearchSettings(**kwargs)
    tree, nodes, limit = _start(root, model_env, value_module, depth, settings)
    max_depth = int(limit.max()) if limit.numel() else 0
    for d in range(max_depth + 1):
        info = bootstrap_leaves(tree, nodes, limit, d)
        if d == max_depth:
            break
        nodes, limit = expand_level(tree, info, nodes, limit)
    return back_up(tree)


def _start(root, model_env, value_module, depth, settings):
    """The search's shared state, the roots' nodes and their depth limits; checks the
    roots and the node budget."""
    if root.batch_dims != 1:
        raise ValueError(f"the planner takes roots of batch [B], got batch_size {tuple(root.batch_size)}")
    batch = root.shape[0]
    # A tensordict built without a device holds its tensors wherever they are: follow them.
    first = next(iter(root.values(True, True)), None)
    device = root.device if root.device is not None else (first.device if first is not None else torch.device("cpu"))
    if isinstance(depth, torch.Tensor):
        limit = depth.to(device=device, dtype=torch.long).reshape(-1)
        if limit.numel() != batch:
            raise ValueError(f"per-root depth has {limit.numel()} entries for {batch} roots")
    else:
        limit = torch.full((batch,), int(depth), dtype=torch.long, device=device)
    if batch and int(limit.min()) < 0:
        raise ValueError(f"depth must be >= 0, got {int(limit.min())}")
    max_depth = int(limit.max()) if batch else 0
    uniform = batch == 0 or int(limit.min()) == max_depth
    action_spec = model_env.full_action_spec[model_env.action_key]
    num_actions = num_actions_of(action_spec)
    state_keys = list(settings.state_keys) if settings.state_keys is not None else planning_state_keys(
        model_env, value_module)
    check_root_keys(root, state_keys)
    nodes = root.select(*state_keys)
    if settings.transposition_key is None and max_depth > 0:
        per_node = sum(nodes.get(k).element_size() * nodes.get(k)[0].numel() for k in state_keys) if batch else 0
        leaves = int((num_actions ** limit.double()).sum()) if not uniform else batch * num_actions**max_depth
        need = leaves * per_node
        if need > settings.max_tree_bytes:
            raise MemoryError(
                f"a depth-{max_depth} tree over {num_actions} actions for {batch} roots has {leaves:,} leaves: "
                f"{need / 2**30:.2f} GiB of node state (> max_tree_bytes = {settings.max_tree_bytes / 2**30:.2f} GiB). "
                f"Lower the depth, plan fewer roots at once, raise max_tree_bytes, or merge transpositions."
            )
    tree = _Tree(model_env, value_module, settings, state_keys, device, action_spec, num_actions, uniform)
    return tree, nodes, limit


def bootstrap_leaves(tree: _Tree, nodes: TensorDictBase, limit: torch.Tensor, d: int) -> dict:
    """Level ``d``: its nodes whose depth limit is ``d`` are leaves, valued by the value
    module (``max_a Q`` in the back-up); the others are to be expanded. Returns the
    level's record."""
    is_leaf = limit == d
    leaf_idx = is_leaf.nonzero().squeeze(-1)
    info = {"n": nodes.shape[0], "leaf_idx": leaf_idx, "exp_idx": (~is_leaf).nonzero().squeeze(-1)}
    if leaf_idx.numel():
        info["leaf_q"] = _leaf_q(tree, nodes if tree.uniform else nodes[leaf_idx])
    tree.levels.append(info)
    return info


def _leaf_q(tree: _Tree, td: TensorDictBase) -> torch.Tensor:
    s = tree.settings
    q = _chunked(lambda x: tree.value_module(x.copy()), td, s.chunk_size).get(s.value_key)
    if q.shape[-1] != tree.num_actions:
        raise ValueError(
            f"the value module writes {s.value_key!r} with {q.shape[-1]} action values, but the model env "
            f"has {tree.num_actions} actions"
        )
    return q.to(torch.float32)


def expand_level(tree: _Tree, info: dict, nodes: TensorDictBase, limit: torch.Tensor):
    """Steps every node of the level to expand by every action in one batched
    ``model_env.step`` (in chunks of ``chunk_size``); terminated children are pruned, and
    the live ones become the next level (merged by :func:`merge_transpositions` when
    ``transposition_key`` is set). Records the rewards, terminal flags and child indices
    ``[n_exp, A]`` in ``info``; returns the next level's nodes and depth limits."""
    env, s, device, n_act = tree.model_env, tree.settings, tree.device, tree.num_actions
    exp_idx = info["exp_idx"]
    n_exp = exp_idx.numel()
    if n_exp == 0:
        tree.counts.append(0)
        info["r"] = torch.zeros(0, n_act, device=device)
        info["t"] = torch.ones(0, n_act, dtype=torch.bool, device=device)
        info["child"] = torch.zeros(0, n_act, dtype=torch.long, device=device)
        return nodes[:0], limit[:0]
    parent = exp_idx.repeat_interleave(n_act)
    batch_td = nodes[parent]
    batch_td.set(env.action_key, encode_actions(torch.arange(n_act, device=device).repeat(n_exp), tree.action_spec))
    if s.model_dtype is not None:
        with torch.autocast(device.type, dtype=s.model_dtype):
            stepped = _chunked(env.step, batch_td, s.chunk_size)
    else:
        stepped = _chunked(env.step, batch_td, s.chunk_size)
    tree.counts.append(n_exp * n_act)
    nxt = stepped.get("next")
    term_key = "terminated" if "terminated" in env.full_done_spec.keys() else env.done_key
    r = nxt.get(env.reward_key).reshape(n_exp, n_act).to(torch.float32)
    t = nxt.get(term_key).reshape(n_exp, n_act).to(torch.bool)
    child_limit = limit[parent]
    live = (~t).reshape(-1).nonzero().squeeze(-1)
    child = torch.full((n_exp * n_act,), -1, dtype=torch.long, device=device)
    if s.transposition_key is None:
        keep = live
        child[live] = torch.arange(live.numel(), device=device)
    else:
        keep, child[live] = merge_transpositions(tree, nxt, live, child_limit)
    info.update(r=r, t=t, child=child.reshape(n_exp, n_act))
    if s.return_levels:
        stepped.set("parent", parent)
        stepped.set("child", child)
        stepped.set("depth_limit", child_limit)
        tree.transitions.append(stepped)
    return nxt.select(*tree.state_keys)[keep], child_limit[keep]


def merge_transpositions(tree: _Tree, nxt: TensorDictBase, live: torch.Tensor, child_limit: torch.Tensor):
    """The live children that share their ``transposition_key`` value (and, with roots of
    several depths, their depth limit) are one node: exact, since a node's value depends
    only on its state and remaining depth. Returns ``(kept, index)``: the child kept for
    each merged node (the first), and each live child's merged node."""
    key_names = tree.settings.transposition_key
    key_names = key_names if isinstance(key_names, list) else [key_names]
    key = torch.cat([nxt.get(k)[live].reshape(live.numel(), -1) for k in key_names], -1)
    if not tree.uniform:  # nodes of different remaining depth have different values
        key = torch.cat([key, child_limit[live].unsqueeze(-1).to(key.dtype)], -1)
    num_unique, inverse = unique_rows(key)
    first = torch.full((num_unique,), live.numel(), dtype=torch.long, device=tree.device)
    first = first.scatter_reduce(0, inverse, torch.arange(live.numel(), device=tree.device), "amin")
    return live[first], inverse


def back_up(tree: _Tree) -> TreeSearchResult:
    """From the deepest level to the roots: ``V(leaf) = max_a Q`` and
    ``V(node) = max_a [r + gamma (1 - t) V(child)]``; ``Xi`` is the bracket at the roots."""
    gamma, return_levels, device = tree.settings.gamma, tree.settings.return_levels, tree.device
    value = values = None
    for d in reversed(range(len(tree.levels))):
        info = tree.levels[d]
        v = torch.zeros(info["n"], device=device)
        q_root = torch.zeros(info["n"], tree.num_actions, device=device) if d == 0 else None
        if info["leaf_idx"].numel():
            v[info["leaf_idx"]] = info["leaf_q"].max(-1).values
            if d == 0:
                q_root[info["leaf_idx"]] = info["leaf_q"]
        if "r" in info and info["exp_idx"].numel():
            cont = torch.zeros_like(info["r"])
            if value is not None and value.numel():
                cont = torch.where(info["t"], 0.0, value[info["child"].clamp(min=0)])
            q_d = info["r"] + gamma * cont
            if return_levels:
                tree.transitions[d].set("node_value", cont.reshape(-1))
            v[info["exp_idx"]] = q_d.max(-1).values
            if d == 0:
                q_root[info["exp_idx"]] = q_d
        if d == 0:
            values = q_root
        value = v
    return TreeSearchResult(values=values, action=values.argmax(-1), nodes_per_level=tree.counts,
                            levels=tree.transitions if return_levels else None)
