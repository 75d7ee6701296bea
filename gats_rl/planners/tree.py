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
function in; a result out); :class:`TreeSearchPolicy` is the ``TensorDictModule``
wrapper used as a TorchRL policy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, OneHot, TensorSpec
from torchrl.envs import EnvBase

__all__ = ["TreeSearchPolicy", "TreeSearchResult", "tree_search", "encode_actions", "tree_size"]


def encode_actions(index: torch.Tensor, spec: TensorSpec) -> torch.Tensor:
    """Action indices ``[N]`` in the encoding of ``spec`` (one-hot or categorical, no batch dims)."""
    if isinstance(spec, OneHot):
        return torch.nn.functional.one_hot(index, spec.space.n).to(spec.dtype)
    if isinstance(spec, Categorical):
        if spec.shape == torch.Size([]):
            return index.to(spec.dtype)
        if spec.shape == torch.Size([1]):
            return index.to(spec.dtype).unsqueeze(-1)
    raise ValueError(
        f"the planner enumerates a single discrete action: it needs a OneHot or Categorical action spec of "
        f"shape () or (1,), got {type(spec).__name__} of shape {tuple(spec.shape)}"
    )


def default_state_keys(model_env: EnvBase) -> list:
    """The keys that make a node's state: ``model_env.planning_state_keys`` when the env
    names them, else all its observation keys."""
    keys = getattr(model_env, "planning_state_keys", None)
    return list(keys) if keys is not None else list(model_env.full_observation_spec.keys(True, True))


def num_actions_of(spec: TensorSpec) -> int:
    if isinstance(spec, (OneHot, Categorical)):
        return int(spec.space.n)
    raise ValueError(f"the planner needs a discrete (OneHot or Categorical) action spec, got {type(spec).__name__}")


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


def _unique_rows(key: torch.Tensor) -> tuple[int, torch.Tensor]:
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


def tree_search(
    root: TensorDictBase,
    model_env: EnvBase,
    value_module: TensorDictModuleBase,
    *,
    depth: int | torch.Tensor,
    gamma: float,
    state_keys: Sequence | None = None,
    value_key="action_value",
    transposition_key=None,
    chunk_size: int | None = None,
    max_tree_bytes: int = 4 * 2**30,
    return_levels: bool = False,
    model_dtype: torch.dtype | None = None,
) -> TreeSearchResult:
    """Expands the full depth-``depth`` tree below each root and returns ``Xi``.

    Args:
        root: tensordict of batch ``[B]`` holding the model env's state keys.
        model_env: a batch-unlocked env (e.g. ``TrueModelEnv``, a GDM world-model env).
        value_module: writes ``value_key`` (``[N, A]``) from the state keys.
        depth: the tree depth, or one depth per root (int64 ``[B]``): roots of
            different depths share the levels they have in common, so agents of several
            depths can plan in one search.
        state_keys: the keys that make a node's state (default: the model env's
            observation keys).
        transposition_key: merge the nodes of a level that share this key's value (a
            list of keys of one dtype: their concatenation).
        chunk_size: step at most this many nodes per ``model_env.step`` call.
        max_tree_bytes: raise before expanding a tree whose deepest level would hold
            more than this many bytes of node state.
        return_levels: keep each level's transitions (for Dyna-Q).
        model_dtype: run the model env's networks under ``torch.autocast`` with this
            dtype (e.g. ``torch.bfloat16``: 2-3x faster GDM on recent CPUs and GPUs).
    """
    if root.batch_dims != 1:
        raise ValueError(f"the planner takes roots of batch [B], got batch_size {tuple(root.batch_size)}")
    batch = root.shape[0]
    device = root.device if root.device is not None else torch.device("cpu")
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
    if state_keys is None:
        state_keys = default_state_keys(model_env)
    missing = [k for k in state_keys if k not in root.keys(True, True)]
    if missing:
        raise KeyError(
            f"the root tensordict lacks the model env's state keys {missing}; it has {list(root.keys(True, True))}"
        )
    nodes = root.select(*state_keys)

    if transposition_key is None and max_depth > 0:
        per_node = sum(nodes.get(k).element_size() * nodes.get(k)[0].numel() for k in state_keys) if batch else 0
        leaves = int((num_actions ** limit.double()).sum()) if not uniform else batch * num_actions**max_depth
        need = leaves * per_node
        if need > max_tree_bytes:
            raise MemoryError(
                f"a depth-{max_depth} tree over {num_actions} actions for {batch} roots has {leaves:,} leaves: "
                f"{need / 2**30:.2f} GiB of node state (> max_tree_bytes = {max_tree_bytes / 2**30:.2f} GiB). "
                f"Lower the depth, plan fewer roots at once, raise max_tree_bytes, or merge transpositions."
            )

    reward_key = model_env.reward_key
    term_key = "terminated" if "terminated" in model_env.full_done_spec.keys() else model_env.done_key
    all_actions = torch.arange(num_actions, device=device)
    tkeys = None
    if transposition_key is not None:
        tkeys = transposition_key if isinstance(transposition_key, list) else [transposition_key]

    def leaf_q(td):
        q = _chunked(lambda x: value_module(x.copy()), td, chunk_size).get(value_key)
        if q.shape[-1] != num_actions:
            raise ValueError(
                f"the value module writes {value_key!r} with {q.shape[-1]} action values, but the model env "
                f"has {num_actions} actions"
            )
        return q.to(torch.float32)

    # Per level d: the nodes that are leaves (bootstrapped) and those expanded; for the
    # expanded ones rewards/terminal flags [n_exp, A] and the child index in level d+1.
    levels, transitions, counts = [], [], []
    for d in range(max_depth + 1):
        n = nodes.shape[0]
        is_leaf = limit == d
        leaf_idx = is_leaf.nonzero().squeeze(-1)
        exp_idx = (~is_leaf).nonzero().squeeze(-1)
        info = {"n": n, "leaf_idx": leaf_idx, "exp_idx": exp_idx}
        if leaf_idx.numel():
            info["leaf_q"] = leaf_q(nodes if uniform else nodes[leaf_idx])
        levels.append(info)
        if d == max_depth:
            break
        n_exp = exp_idx.numel()
        if n_exp == 0:
            counts.append(0)
            nodes, limit = nodes[:0], limit[:0]
            info["r"] = torch.zeros(0, num_actions, device=device)
            info["t"] = torch.ones(0, num_actions, dtype=torch.bool, device=device)
            info["child"] = torch.zeros(0, num_actions, dtype=torch.long, device=device)
            continue
        parent = exp_idx.repeat_interleave(num_actions)
        batch_td = nodes[parent]
        batch_td.set(model_env.action_key, encode_actions(all_actions.repeat(n_exp), action_spec))
        if model_dtype is not None:
            with torch.autocast(device.type, dtype=model_dtype):
                stepped = _chunked(model_env.step, batch_td, chunk_size)
        else:
            stepped = _chunked(model_env.step, batch_td, chunk_size)
        counts.append(n_exp * num_actions)
        nxt = stepped.get("next")
        r = nxt.get(reward_key).reshape(n_exp, num_actions).to(torch.float32)
        t = nxt.get(term_key).reshape(n_exp, num_actions).to(torch.bool)
        child_limit = limit[parent]
        live = (~t).reshape(-1).nonzero().squeeze(-1)
        child = torch.full((n_exp * num_actions,), -1, dtype=torch.long, device=device)
        if tkeys is None:
            keep = live
            child[live] = torch.arange(live.numel(), device=device)
        else:
            key = torch.cat([nxt.get(k)[live].reshape(live.numel(), -1) for k in tkeys], -1)
            if not uniform:  # nodes of different remaining depth have different values
                key = torch.cat([key, child_limit[live].unsqueeze(-1).to(key.dtype)], -1)
            num_unique, inverse = _unique_rows(key)
            first = torch.full((num_unique,), live.numel(), dtype=torch.long, device=device)
            first = first.scatter_reduce(0, inverse, torch.arange(live.numel(), device=device), "amin")
            keep = live[first]
            child[live] = inverse
        info.update(r=r, t=t, child=child.reshape(n_exp, num_actions))
        if return_levels:
            stepped.set("parent", parent)
            stepped.set("child", child)
            stepped.set("depth_limit", child_limit)
            transitions.append(stepped)
        nodes = nxt.select(*state_keys)[keep]
        limit = child_limit[keep]

    # Back up from the deepest level: V(leaf) = max_a Q, V(node) = max_a [r + gamma (1 - t) V(child)].
    value = None
    values = None
    for d in reversed(range(len(levels))):
        info = levels[d]
        v = torch.zeros(info["n"], device=device)
        q_root = torch.zeros(info["n"], num_actions, device=device) if d == 0 else None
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
                transitions[d].set("node_value", cont.reshape(-1))
            v[info["exp_idx"]] = q_d.max(-1).values
            if d == 0:
                q_root[info["exp_idx"]] = q_d
        if d == 0:
            values = q_root
        value = v
    return TreeSearchResult(
        values=values, action=values.argmax(-1), nodes_per_level=counts,
        levels=transitions if return_levels else None,
    )


class TreeSearchPolicy(TensorDictModuleBase):
    """The GATS planner as a TorchRL policy.

    Reads the model env's state keys (its observation keys unless ``state_keys`` is
    given) from a root tensordict of batch ``[B]`` (or ``[]``). Writes ``action_key``
    (the argmax of ``Xi`` in the model env's action encoding), ``plan_value_key``
    (``Xi(x, a)``, ``[B, A]``) and ``chosen_plan_value_key`` (``[B, 1]``).
    With ``return_tree=True`` the last search's per-level transitions are kept in
    ``self.last_tree`` (a list of tensordicts, see :class:`TreeSearchResult`).

    Args:
        model_env: batch-unlocked TorchRL env used as the model (true or learned).
        value_module: a ``QValueActor`` or any module writing ``value_key`` ``[N, A]``.
        depth: tree depth ``H`` (0 = greedy Q).
        gamma: discount.
        transposition_key: opt-in exact merge of equal states per level.
        chunk_size: cap on nodes per model call.
        max_tree_bytes: node-budget guard (see :func:`tree_search`).
        model_dtype: autocast dtype for the model env (see :func:`tree_search`).
    """

    def __init__(
        self,
        model_env: EnvBase,
        value_module: TensorDictModuleBase,
        *,
        depth: int | torch.Tensor,
        gamma: float = 0.99,
        state_keys: Sequence | None = None,
        action_key="action",
        value_key="action_value",
        plan_value_key="plan_value",
        chosen_plan_value_key="chosen_plan_value",
        transposition_key=None,
        chunk_size: int | None = None,
        max_tree_bytes: int = 4 * 2**30,
        return_tree: bool = False,
        model_dtype: torch.dtype | None = None,
    ):
        super().__init__()
        if model_env.batch_locked:
            raise ValueError(
                f"the planner steps whole tree levels of any size: model_env must be batch-unlocked, but "
                f"{type(model_env).__name__} is locked to batch_size {tuple(model_env.batch_size)}"
            )
        self.model_env = model_env
        self.value_module = value_module
        # An int, or one depth per root (int64 [B]) when the roots are of several agents.
        self.depth = depth if isinstance(depth, torch.Tensor) else int(depth)
        self.gamma = float(gamma)
        self.state_keys = list(state_keys) if state_keys is not None else default_state_keys(model_env)
        self.action_key = action_key
        self.value_key = value_key
        self.plan_value_key = plan_value_key
        self.chosen_plan_value_key = chosen_plan_value_key
        self.transposition_key = transposition_key
        self.chunk_size = chunk_size
        self.max_tree_bytes = max_tree_bytes
        self.return_tree = return_tree
        self.model_dtype = model_dtype
        self.action_spec = model_env.full_action_spec[model_env.action_key]
        self.num_actions = num_actions_of(self.action_spec)
        self.in_keys = list(self.state_keys)
        self.out_keys = [action_key, plan_value_key, chosen_plan_value_key]
        self.last_tree: list[TensorDictBase] | None = None

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        root = tensordict.unsqueeze(0) if unbatched else tensordict
        if root.batch_dims != 1:
            root = root.reshape(-1)
        result = tree_search(
            root, self.model_env, self.value_module, depth=self.depth, gamma=self.gamma,
            state_keys=self.state_keys, value_key=self.value_key, transposition_key=self.transposition_key,
            chunk_size=self.chunk_size, max_tree_bytes=self.max_tree_bytes, return_levels=self.return_tree,
            model_dtype=self.model_dtype,
        )
        self.last_tree = result.levels
        shape = tensordict.batch_size
        values = result.values.reshape(*shape, self.num_actions)
        action = encode_actions(result.action, self.action_spec).reshape(*shape, *self.action_spec.shape)
        tensordict.set(self.action_key, action)
        tensordict.set(self.plan_value_key, values)
        tensordict.set(self.chosen_plan_value_key, values.max(-1, keepdim=True).values)
        return tensordict


def make_tree_levels_td(levels: list[TensorDictBase]) -> TensorDict:
    """The per-level transitions as one tensordict ``{"level_0": ..., "level_1": ...}``."""
    return TensorDict({f"level_{d}": lvl for d, lvl in enumerate(levels)}, batch_size=[])
