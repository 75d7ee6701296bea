"""Dyna-Q: which of the tree's generated transitions go to the replay buffer.

The paper (its table of approaches) tries several ways of picking transitions from
the search tree: the leaves, random nodes, the greedy-Q path, the epsilon-greedy
path, and nodes at a depth drawn from a geometric distribution. Each is a small
callable ``strategy(levels, value_module) -> TensorDict [N]`` over the per-level
transitions that :func:`gats_rl.planners.tree_search` returns with
``return_levels=True`` (level ``d`` holds every expanded transition at depth ``d``;
node ``j``'s transitions are rows ``j*A .. j*A+A-1``; ``"child"`` is the index of
the reached node in the next level, ``-1`` when terminal). Pick one by name with
:func:`make_dyna_strategy`.

:class:`DynaQStage` is the strategy as a policy stage: placed after a
:class:`~gats_rl.planners.TreeSearchPolicy` built with ``return_tree=True`` in a
``TensorDictSequential``, it reads the tree the planner wrote, hands the picked
transitions to a replay buffer (or any callable), and removes the tree from the
tensordict so that it never reaches the collector's batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = [
    "pick_per_group",
    "DYNA_STRATEGIES",
    "LeafNodes",
    "RandomNodes",
    "GreedyPath",
    "EpsilonGreedyPath",
    "GeometricDepth",
    "make_dyna_strategy",
    "transition_keys",
    "DynaQStage",
]


def transition_keys(state_keys: Sequence) -> list:
    """The keys a replay transition needs: the state, the action, and the next state, reward and done flags."""
    keys = [*state_keys, "action"]
    keys += [("next", k) for k in state_keys]
    keys += [("next", "reward"), ("next", "done"), ("next", "terminated")]
    return keys


def _select(level: TensorDictBase, index: torch.Tensor, keys: Sequence | None) -> TensorDictBase:
    out = level[index]
    return out.select(*keys, strict=False) if keys is not None else out


def _cat(parts: list[TensorDictBase]) -> TensorDictBase:
    parts = [p for p in parts if p.numel()]
    return torch.cat(parts, 0) if parts else None


def pick_per_group(n: int, num: int | None, generator=None, group: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of ``num`` of ``n`` rows drawn uniformly without replacement (all if ``num``
    is None or larger), or, with ``group`` (``[n]``), ``num`` per distinct group value."""
    if group is None:
        if num is None or num >= n:
            return torch.arange(n)
        return torch.randperm(n, generator=generator)[:num]
    if num is None:
        return torch.arange(n)
    # A random order, then stably by group: each group's rows come in random order, and
    # the first `num` of each group are kept (one sort, no loop over groups).
    order = torch.randperm(n, generator=generator)
    order = order[torch.argsort(group[order], stable=True)]
    g = group[order]
    first = torch.ones(n, dtype=torch.bool)
    first[1:] = g[1:] != g[:-1]
    start = torch.cummax(torch.where(first, torch.arange(n), torch.zeros(n, dtype=torch.long)), 0).values
    return order[(torch.arange(n) - start) < num]


def _group(td: TensorDictBase, group_key) -> torch.Tensor | None:
    return None if group_key is None else td.get(group_key).reshape(td.shape[0], -1)[:, 0]


class LeafNodes:
    """Up to ``num`` random transitions into leaves: those of each root's deepest level
    (the deepest level of the tree when all roots have one depth; all of them if
    ``num`` is None). With ``group_key`` (e.g. ``"member"`` when one tree plans for
    several agents), up to ``num`` per value of that key."""

    def __init__(self, num: int | None = None, keys: Sequence | None = None, generator=None, group_key=None):
        self.num, self.keys, self.generator, self.group_key = num, keys, generator, group_key

    def __call__(self, levels, value_module=None):
        parts = []
        for d, lvl in enumerate(levels):
            if "depth_limit" in lvl.keys():
                rows = (lvl.get("depth_limit") == d + 1).nonzero().squeeze(-1)
            else:
                rows = torch.arange(lvl.shape[0]) if d == len(levels) - 1 else torch.arange(0)
            if rows.numel():
                parts.append(lvl[rows])
        leaves = _cat(parts)
        if leaves is None:
            return None
        index = pick_per_group(leaves.shape[0], self.num, self.generator, _group(leaves, self.group_key))
        return _select(leaves, index, self.keys)


class RandomNodes:
    """``num`` transitions drawn uniformly from the whole tree (without replacement);
    with ``group_key``, ``num`` per value of that key."""

    def __init__(self, num: int, keys: Sequence | None = None, generator=None, group_key=None):
        self.num, self.keys, self.generator, self.group_key = num, keys, generator, group_key

    def __call__(self, levels, value_module=None):
        if self.group_key is not None:
            tree = _cat([lvl for lvl in levels])
            if tree is None:
                return None
            return _select(tree, pick_per_group(tree.shape[0], self.num, self.generator, _group(tree, self.group_key)),
                           self.keys)
        sizes = torch.tensor([lvl.shape[0] for lvl in levels])
        total = int(sizes.sum())
        flat = torch.randperm(total, generator=self.generator)[: self.num]
        offsets = torch.cumsum(sizes, 0) - sizes
        parts = []
        for d, lvl in enumerate(levels):
            mine = flat[(flat >= offsets[d]) & (flat < offsets[d] + sizes[d])] - offsets[d]
            parts.append(_select(lvl, mine, self.keys))
        return _cat(parts)


class GeometricDepth:
    """``num`` transitions: for each, a depth ``d ~ Geometric(p)`` (``P(d) ∝ (1-p)^d``,
    truncated to the tree) and a uniform transition of that level."""

    def __init__(self, num: int, p: float = 0.5, keys: Sequence | None = None, generator=None):
        if not 0 < p <= 1:
            raise ValueError(f"GeometricDepth needs 0 < p <= 1, got {p}")
        self.num, self.p, self.keys, self.generator = num, p, keys, generator

    def depth_probs(self, depth: int) -> torch.Tensor:
        w = (1 - self.p) ** torch.arange(depth, dtype=torch.float64)
        return w / w.sum()

    def __call__(self, levels, value_module=None):
        live = [d for d, lvl in enumerate(levels) if lvl.shape[0]]
        probs = self.depth_probs(len(levels))[live]
        picks = torch.multinomial(probs / probs.sum(), self.num, replacement=True, generator=self.generator)
        parts = []
        for j, d in enumerate(live):
            k = int((picks == j).sum())
            if k:
                idx = torch.randint(levels[d].shape[0], (k,), generator=self.generator)
                parts.append(_select(levels[d], idx, self.keys))
        return _cat(parts)


class GreedyPath:
    """From every root, the path that follows ``argmax_a Q(x, a)`` of the value module
    through the tree: up to ``depth`` transitions per root (a path stops at a terminal).
    With ``eps > 0`` each step takes a uniformly random action with probability ``eps``
    (the epsilon-greedy path)."""

    def __init__(self, eps: float = 0.0, value_key="action_value", state_keys: Sequence | None = None,
                 keys: Sequence | None = None, generator=None):
        self.eps, self.value_key, self.state_keys, self.keys, self.generator = eps, value_key, state_keys, keys, generator

    def __call__(self, levels, value_module):
        first = levels[0]
        if first.shape[0] == 0:
            return None
        parent0 = first.get("parent")
        num_actions = int((parent0 == parent0[0]).sum())
        nodes = parent0[::num_actions]  # the expanded roots
        state_keys = self.state_keys or [k for k in first.keys(True, True) if k not in (
            "action", "parent", "child", "node_value", "depth_limit") and not (isinstance(k, tuple) and k[0] == "next")]
        parts = []
        for lvl in levels:
            if nodes.numel() == 0 or lvl.shape[0] == 0:
                break
            # Row of each expanded node's first transition; nodes that are leaves have none.
            parent = lvl.get("parent")
            row_of_node = torch.full((int(parent.max()) + 1,), -1, dtype=torch.long)
            row_of_node[parent[::num_actions]] = torch.arange(0, lvl.shape[0], num_actions)
            nodes = nodes[nodes < row_of_node.numel()]
            rows = row_of_node[nodes]
            rows = rows[rows >= 0]
            if rows.numel() == 0:
                break
            with torch.no_grad():
                q = value_module(lvl[rows].select(*state_keys).copy()).get(self.value_key)
            action = q.argmax(-1)
            if self.eps > 0:
                explore = torch.rand(action.shape, generator=self.generator) < self.eps
                action = torch.where(explore, torch.randint(num_actions, action.shape, generator=self.generator), action)
            chosen = rows + action
            parts.append(_select(lvl, chosen, self.keys))
            child = lvl.get("child")[chosen]
            nodes = child[child >= 0]
        return _cat(parts)


class EpsilonGreedyPath(GreedyPath):
    """:class:`GreedyPath` with a random action with probability ``eps`` at each step."""

    def __init__(self, eps: float = 0.1, **kwargs):
        super().__init__(eps=eps, **kwargs)


DYNA_STRATEGIES: dict[str, Callable] = {
    "leaves": LeafNodes,
    "random": RandomNodes,
    "greedy_path": GreedyPath,
    "eps_greedy_path": EpsilonGreedyPath,
    "geometric": GeometricDepth,
}


def make_dyna_strategy(name: str, **kwargs):
    """A strategy by its config name: one of ``DYNA_STRATEGIES``."""
    if name not in DYNA_STRATEGIES:
        raise ValueError(f"unknown Dyna-Q strategy {name!r}; choose one of {sorted(DYNA_STRATEGIES)}")
    return DYNA_STRATEGIES[name](**kwargs)


class DynaQStage(TensorDictModuleBase):
    """Dyna-Q as a policy stage after the planner.

    Reads ``tree_key`` (the per-level transitions a ``TreeSearchPolicy`` with
    ``return_tree=True`` writes), lets ``strategy`` pick transitions from it, and passes
    them (restricted to ``keys``) to ``sink``: a replay buffer (``sink.extend``) or a
    callable. Then deletes ``tree_key``, so the tree goes no further than this stage.
    Writes nothing else. Set ``recording = False`` to drop trees without storing
    (evaluation episodes).

    Args:
        strategy: a Dyna-Q strategy (see :data:`DYNA_STRATEGIES`).
        sink: where the picked transitions go.
        value_module: the Q module that path strategies follow (the planner's).
        keys: the transition keys to keep (default: all the tree holds).
        tree_key: the planner's ``tree`` key.
    """

    def __init__(self, strategy, sink, *, value_module=None, keys: Sequence | None = None,
                 tree_key: NestedKey = "search_tree"):
        super().__init__()
        self.strategy, self.sink, self.value_module = strategy, sink, value_module
        self.keys = list(keys) if keys is not None else None
        self.tree_key = tree_key
        self.in_keys, self.out_keys = [tree_key], []
        self.recording = True

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.tree_key not in tensordict.keys(True):
            return tensordict
        levels = tensordict.get_non_tensor(self.tree_key)
        del tensordict[self.tree_key]
        if self.recording and levels:
            picked = self.strategy(levels, self.value_module)
            if picked is not None and picked.numel():
                picked = picked.select(*self.keys) if self.keys is not None else picked
                if hasattr(self.sink, "extend"):
                    self.sink.extend(picked.clone())
                else:
                    self.sink(picked)
        return tensordict
