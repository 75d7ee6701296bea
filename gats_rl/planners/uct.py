"""Batched UCT (Kocsis & Szepesvári 2006) on a TorchRL model-based env.

The full tree of :mod:`gats_rl.planners.search` costs ``A + A^2 + ... + A^H`` model
calls per root, so depth is what the paper could not afford. UCT spends a fixed budget
of simulations where the values say it matters, to any depth up to ``max_depth``.

One simulation per root, all roots at once:

1. **Select.** From the root, follow the edge of highest score (a TorchRL score module:
   ``PUCTScore`` with a softmax-of-Q prior, ``UCBScore``, or the classic UCB1 below) while
   the edge is already expanded, does not terminate, and its child is above the depth
   limit. One batched gather per level for every root.
2. **Expand.** The roots whose selected edge is new step it: ONE ``model_env.step`` over
   those roots' nodes, and ONE value-module call on the new non-terminal children. An
   edge is stepped once: the model is treated as deterministic (a learned, noisy GDM is
   sampled once per edge, as the full tree does), so revisiting an edge costs no call.
3. **Back up** along the path, for every root at once.

Values. A node created at state ``x`` starts with the value module's ``Q(x, .)`` on each
of its edges. An expanded edge's value is ``r + gamma * (1 - terminated) * V(child)``.
With ``backup="max"`` (the default) ``V(node) = max_a`` of its edges' values, so the
root values are exactly the GATS ``Xi`` of the expanded sub-tree, with unexpanded edges
bootstrapped by ``Q``: once the whole depth-``H`` tree is expanded they equal the full
tree's ``Xi`` (tested), and with fewer simulations they are ``Xi`` of a tree whose
leaves sit at different depths. ``backup="mean"`` is classic UCT: an edge's value is the
mean of the returns of the simulations through it, each bootstrapped with ``max_a Q`` at
its last node. Scores see values min-max normalised over each root's tree (MuZero's
``MinMaxStats``), so the exploration constant does not depend on the reward scale (the
PUCT prior ``softmax(Q / prior_temperature)`` still does, through its temperature).

Roots, budgets and depths are batched: ``num_simulations`` and ``max_depth`` may be one
per root (int64 ``[B]``), so agents of several budgets plan in one search.

:func:`uct_search` is the functional core (``mctx``-style: roots, model, value function
and settings in, a result out), each simulation its three phases :func:`select`,
:func:`expand` and :func:`back_up` on one batched tree state; its settings are one
:class:`UCTSettings`, bound once and shared with the policy and the table kernel.
:class:`UCTSearchPolicy` is the ``TensorDictModule`` policy, with the contract of
:class:`~gats_rl.planners.TreeSearchPolicy`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.modules.mcts import MCTSScore, PUCTScore, UCBScore

from gats_rl.conversions import encode_actions, num_actions_of
from gats_rl.planners.policy import TreeSearchPolicy
from gats_rl.planners.search import check_root_keys, planning_state_keys

__all__ = ["UCTSearchResult", "UCTSettings", "uct_search", "select", "expand", "back_up", "UCTSearchPolicy",
           "UCB1Score", "make_score_module", "pick_with_tie_break", "EXPLORATIONS", "BACKUPS", "ACTION_RULES"]

EXPLORATIONS = ("puct", "ucb", "ucb1")
BACKUPS = ("max", "mean")
ACTION_RULES = ("max_value", "most_visited")
DEFAULT_C = {"puct": 1.25, "ucb": math.sqrt(2), "ucb1": math.sqrt(2)}


class UCB1Score(MCTSScore):
    """Kocsis & Szepesvári's UCB1, the score of UCT: ``win_count / visits + c * sqrt(ln(total_visits) / visits)``,
    ``+inf`` for an edge never visited.

    Written here because TorchRL's ``UCBScore`` is a different rule
    (``c * sqrt(total_visits) / (1 + visits)``, PUCT without a prior) and its
    ``UCB1TunedScore`` adds a variance term. Reads ``win_count_key``, ``visits_key``,
    ``total_visits_key``; writes ``score_key``, like TorchRL's score modules."""

    def __init__(self, *, c: float = math.sqrt(2), win_count_key: NestedKey = "win_count",
                 visits_key: NestedKey = "visits", total_visits_key: NestedKey = "total_visits",
                 score_key: NestedKey = "score"):
        super().__init__()
        self.c = float(c)
        self.win_count_key, self.visits_key = win_count_key, visits_key
        self.total_visits_key, self.score_key = total_visits_key, score_key
        self.in_keys = [win_count_key, total_visits_key, visits_key]
        self.out_keys = [score_key]

    def forward(self, node: TensorDictBase) -> TensorDictBase:
        visits = node.get(self.visits_key)
        total = node.get(self.total_visits_key)
        if 0 < total.ndim < visits.ndim:
            total = total.unsqueeze(-1)
        seen = visits >= 1
        safe = visits.clamp(min=1)
        score = node.get(self.win_count_key) / safe + self.c * (total.clamp(min=1).log() / safe).sqrt()
        node.set(self.score_key, torch.where(seen, score, torch.full_like(score, math.inf)))
        return node


def make_score_module(exploration: str, c: float | None = None) -> MCTSScore:
    """The score module of ``exploration`` (one of :data:`EXPLORATIONS`), reading the
    planner's keys ``win_count``, ``visits``, ``total_visits`` (and ``prior_prob``)."""
    if exploration not in EXPLORATIONS:
        raise ValueError(f"unknown UCT exploration {exploration!r}; choose one of {list(EXPLORATIONS)}")
    c = DEFAULT_C[exploration] if c is None else float(c)
    if c < 0:
        raise ValueError(f"the exploration constant must be >= 0, got c={c}")
    return {"puct": PUCTScore, "ucb": UCBScore, "ucb1": UCB1Score}[exploration](c=c)


@dataclass
class UCTSearchResult:
    """``values``: the root edges' values ``[B, A]`` (``Xi`` of the expanded sub-tree with
    ``backup="max"``); ``visits``: the root edges' visit counts ``[B, A]``; ``action``:
    the chosen first action ``[B]``; ``model_calls``: edges stepped per root ``[B]``;
    ``num_nodes``: nodes in each root's tree ``[B]`` (the root included); ``depth``: the
    deepest node per root ``[B]``; ``tree``: when asked for, the tree's tensors
    (``child``, ``reward``, ``terminated``, ``expanded``, ``edge_value``, ``visits``
    ``[B, C, A]``; ``node_depth`` ``[B, C]``)."""

    values: torch.Tensor
    visits: torch.Tensor
    action: torch.Tensor
    model_calls: torch.Tensor
    num_nodes: torch.Tensor
    depth: torch.Tensor
    tree: dict | None = None


def check_settings(backup: str, action_rule: str, prior_temperature: float = 1.0,
                   exploration: str | None = None) -> None:
    """Raises a ``ValueError`` naming a bad UCT setting and what is allowed."""
    if exploration is not None and exploration not in EXPLORATIONS:
        raise ValueError(f"unknown UCT exploration {exploration!r}; choose one of {list(EXPLORATIONS)}")
    if backup not in BACKUPS:
        raise ValueError(f"unknown UCT backup {backup!r}; choose one of {list(BACKUPS)}")
    if action_rule not in ACTION_RULES:
        raise ValueError(f"unknown UCT action_rule {action_rule!r}; choose one of {list(ACTION_RULES)}")
    if prior_temperature <= 0:
        raise ValueError(f"prior_temperature must be > 0, got {prior_temperature}")


def _per_root(value, batch: int, device, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor) and value.numel() == 1 and batch != 1:
        value = int(value)  # one budget for every root
    if isinstance(value, torch.Tensor):
        out = value.to(device=device, dtype=torch.long).reshape(-1)
        if out.numel() != batch:
            raise ValueError(f"per-root {name} has {out.numel()} entries for {batch} roots")
    else:
        out = torch.full((batch,), int(value), dtype=torch.long, device=device)
    if batch and int(out.min()) < 0:
        raise ValueError(f"{name} must be >= 0, got {int(out.min())}")
    return out


def pick_with_tie_break(score: torch.Tensor, tie_break: torch.Tensor) -> torch.Tensor:
    """Argmax of ``score``; ties (two unvisited UCB1 edges, equal visit counts) go to the
    higher ``tie_break``, then to the lower action index."""
    best = score.amax(-1, keepdim=True)
    return torch.where(score >= best, tie_break, torch.full_like(tie_break, -math.inf)).argmax(-1)


@dataclass(frozen=True)
class UCTSettings:
    """UCT's settings, bound once (``mctx``'s style): :func:`uct_search` takes them,
    :class:`UCTSearchPolicy` builds them once, and the table kernel
    (:func:`~gats_rl.study.tabular_uct.table_uct`) takes the same object.

    Args:
        gamma: discount.
        exploration: ``"puct"`` (TorchRL's ``PUCTScore``, prior ``softmax(Q / prior_temperature)``
            of the node's state), ``"ucb"`` (TorchRL's ``UCBScore``) or ``"ucb1"`` (:class:`UCB1Score`).
        c: the exploration constant (default: 1.25 for PUCT, sqrt(2) otherwise).
        prior_temperature: of the PUCT prior.
        backup: ``"max"`` (``Xi`` of the expanded sub-tree) or ``"mean"`` (classic UCT).
        action_rule: ``"max_value"`` (argmax of the root values) or ``"most_visited"``.
        state_keys: the keys that make a node's state (default: :func:`planning_state_keys`).
        value_key: what the value module writes (``[N, A]``).
        model_dtype: run the model env under ``torch.autocast`` with this dtype.
        max_tree_bytes: raise before allocating trees whose node states exceed this.
        return_tree: keep the tree's tensors in the result.
    """

    gamma: float
    exploration: str = "puct"
    c: float | None = None
    prior_temperature: float = 1.0
    backup: str = "max"
    action_rule: str = "max_value"
    state_keys: tuple | None = None
    value_key: object = "action_value"
    model_dtype: torch.dtype | None = None
    max_tree_bytes: int = 4 * 2**30
    return_tree: bool = False

    def __post_init__(self):
        check_settings(self.backup, self.action_rule, self.prior_temperature, self.exploration)
        if self.state_keys is not None:
            object.__setattr__(self, "state_keys", tuple(self.state_keys))

    @property
    def exploration_constant(self) -> float:
        return float(DEFAULT_C[self.exploration] if self.c is None else self.c)


class _UCTTree:
    """The trees of one batched search: every root's nodes, edges and counters as
    ``[B, capacity(, A)]`` tensors, shared by the phases."""

    def __init__(self, root, model_env, value_module, sims, limit, settings: UCTSettings, score_module):
        self.model_env, self.value_module, self.settings, self.score_module = model_env, value_module, settings, score_module
        batch = self.batch = root.shape[0]
        self.action_spec = model_env.full_action_spec[model_env.action_key]
        self.num_actions = num_actions = num_actions_of(self.action_spec)
        state_keys = self.state_keys = (list(settings.state_keys) if settings.state_keys is not None
                                        else planning_state_keys(model_env, value_module))
        check_root_keys(root, state_keys)
        # A tensordict built without a device holds its tensors wherever they are: follow them.
        self.td_device = root.device
        device = self.device = root.device if root.device is not None else root.get(state_keys[0]).device
        self.sims, self.limit = _per_root(sims, batch, device, "num_simulations"), _per_root(limit, batch, device,
                                                                                             "max_depth")
        self.reward_key = model_env.reward_key
        self.term_key = "terminated" if "terminated" in model_env.full_done_spec.keys() else model_env.done_key
        self.max_limit = int(self.limit.max()) if batch else 0
        self.searching = self.sims.clamp(max=1) * self.limit.clamp(max=1)  # roots with a budget and a depth
        capacity = self.capacity = 1 + (int((self.sims * self.searching).max()) if batch else 0)  # a node a simulation
        per_node = sum(root.get(k).element_size() * root.get(k)[0].numel() for k in state_keys) if batch else 0
        per_node += 31 * num_actions + 12  # edge values, counts, flags, children; node value and depth
        if batch * capacity * per_node > settings.max_tree_bytes:
            raise MemoryError(
                f"UCT trees of {capacity:,} nodes for {batch} roots hold {batch * capacity * per_node / 2**30:.2f} GiB "
                f"of node state (> max_tree_bytes = {settings.max_tree_bytes / 2**30:.2f} GiB). Use fewer simulations, "
                f"plan fewer roots at once, or raise max_tree_bytes."
            )
        self.rows = torch.arange(batch, device=device)
        self.nodes = {k: root.get(k).new_zeros((batch, capacity, *root.get(k).shape[1:])) for k in state_keys}
        for k in state_keys:
            self.nodes[k][:, 0] = root.get(k)
        q_root = self.leaf_q(root.select(*state_keys))
        edge_shape = (batch, capacity, num_actions)
        self.prior_q = torch.zeros(edge_shape, device=device)
        self.prior_q[:, 0] = q_root
        self.edge_value = self.prior_q.clone()
        self.node_value = torch.zeros(batch, capacity, device=device)
        self.node_value[:, 0] = q_root.amax(-1)
        self.value_sum = torch.zeros(edge_shape, device=device)
        self.visits = torch.zeros(edge_shape, device=device)
        self.reward = torch.zeros(edge_shape, device=device)
        self.terminal = torch.zeros(edge_shape, dtype=torch.bool, device=device)
        self.expanded = torch.zeros(edge_shape, dtype=torch.bool, device=device)
        # Max backups only: an edge is solved when its value is final (it terminates, its
        # child is at the depth limit, or its child's edges are all solved). Selection skips
        # solved edges, since a simulation through one cannot change any value, and a root
        # whose edges are all solved stops early: the whole tree is expanded.
        self.solved = torch.zeros(edge_shape, dtype=torch.bool, device=device)
        self.root_solved = torch.zeros(batch, dtype=torch.bool, device=device)
        self.use_solver = settings.backup == "max"
        self.child = torch.zeros(edge_shape, dtype=torch.long, device=device)
        self.node_depth = torch.zeros(batch, capacity, dtype=torch.long, device=device)
        self.num_nodes = torch.ones(batch, dtype=torch.long, device=device)
        self.model_calls = torch.zeros(batch, dtype=torch.long, device=device)
        self.q_min, self.q_max = q_root.amin(-1), q_root.amax(-1)
        self.all_actions = torch.arange(num_actions, device=device)

    def leaf_q(self, td: TensorDictBase) -> torch.Tensor:
        key = self.settings.value_key
        q = self.value_module(td.copy()).get(key)
        if q.shape[-1] != self.num_actions:
            raise ValueError(
                f"the value module writes {key!r} with {q.shape[-1]} action values, but the model env "
                f"has {self.num_actions} actions"
            )
        return q.to(torch.float32).reshape(td.shape[0], self.num_actions)

    def scores(self, node: torch.Tensor) -> torch.Tensor:
        """The selected edge at ``node`` of every root: the score module's argmax."""
        rows = self.rows
        value = self.edge_value[rows, node].double()
        norm = (value - self.q_min.double().unsqueeze(-1)) / (self.q_max - self.q_min).double().clamp(
            min=1e-8).unsqueeze(-1)
        n = self.visits[rows, node].double()
        # The score modules divide win_count by visits: an unvisited edge would be 0/0.
        # Counts clamped at 1e-200 keep win_count / visits = the value, and leave the
        # (1 + visits) of the exploration terms exact in float64.
        safe = n.clamp(min=1e-200)
        td = TensorDict({"win_count": norm * safe, "visits": torch.where(n >= 1, n, safe), "total_visits": n.sum(-1),
                         "prior_prob": torch.softmax(self.prior_q[rows, node].double() / self.settings.prior_temperature,
                                                     -1)},
                        batch_size=[self.batch])
        score = self.score_module(td).get("score")
        if self.use_solver:
            score = torch.where(self.solved[rows, node], -math.inf, score)
        return pick_with_tie_break(score, norm)


def uct_search(
    root: TensorDictBase,
    model_env: EnvBase,
    value_module: TensorDictModuleBase,
    *,
    num_simulations: int | torch.Tensor,
    max_depth: int | torch.Tensor,
    settings: UCTSettings | None = None,
    score_module: MCTSScore | None = None,
    **kwargs,
) -> UCTSearchResult:
    """Runs ``num_simulations`` UCT simulations below each root and returns the root values:
    each simulation is :func:`select`, :func:`expand`, :func:`back_up`, for every root at once.

    Args:
        root: tensordict of batch ``[B]`` holding the model env's state keys.
        model_env: a batch-unlocked env (``TrueModelEnv``, ``GATSWorldModelEnv``, a user's
            ``ModelBasedEnvBase``).
        value_module: writes ``settings.value_key`` (``[N, A]``) from the state keys; it
            bootstraps the leaves and gives each new node's edges their first values.
        num_simulations: simulations per root (int, or int64 ``[B]``). Each expands at
            most one edge, so it is also the most model calls a root can use.
        max_depth: the deepest node a simulation may create (int, or int64 ``[B]``); 0 is greedy Q.
        settings: a :class:`UCTSettings`; or its fields as keywords (``gamma=0.9, backup="mean"``).
        score_module: any TorchRL ``MCTSScore`` reading ``win_count``, ``visits``,
            ``total_visits`` and ``prior_prob`` and writing ``score``, instead of ``settings.exploration``.
    """
    if settings is not None and kwargs:
        raise TypeError(f"uct_search takes settings= or its fields as keywords, not both (got {sorted(kwargs)})")
    settings = settings if settings is not None else UCTSettings(**kwargs)
    if root.batch_dims != 1:
        raise ValueError(f"the planner takes roots of batch [B], got batch_size {tuple(root.batch_size)}")
    if score_module is None:
        score_module = make_score_module(settings.exploration, settings.c)
    tree = _UCTTree(root, model_env, value_module, num_simulations, max_depth, settings, score_module)
    for s in range(int((tree.sims * tree.searching).max()) if tree.batch else 0):
        active = (tree.sims > s) & (tree.searching > 0) & ~tree.root_solved
        if not bool(active.any()):
            break
        path, leaf_node, leaf_action, leaf_level = select(tree, active)
        expand(tree, active, leaf_node, leaf_action)
        back_up(tree, path, leaf_level)
    return _result(tree)


def select(tree: _UCTTree, active: torch.Tensor):
    """From each active root, the edge of highest score while the edge is expanded, does
    not terminate and its child is above the depth limit (one batched gather per level).
    Returns the path (``(node, action, live)`` per level) and each root's last edge and level."""
    batch, device, rows = tree.batch, tree.device, tree.rows
    cur = torch.zeros(batch, dtype=torch.long, device=device)
    stopped = ~active
    leaf_node, leaf_action = cur.clone(), cur.clone()
    leaf_level = torch.zeros(batch, dtype=torch.long, device=device)
    path = []
    for level in range(tree.max_limit):
        a = tree.scores(cur)
        live = ~stopped
        path.append((cur, a, live))
        leaf_node = torch.where(live, cur, leaf_node)
        leaf_action = torch.where(live, a, leaf_action)
        leaf_level = torch.where(live, level, leaf_level)
        ch = tree.child[rows, cur, a]
        go = live & tree.expanded[rows, cur, a] & ~tree.terminal[rows, cur, a] & (tree.node_depth[rows, ch] < tree.limit)
        stopped = ~go
        cur = torch.where(go, ch, cur)
        if not bool(go.any()):
            break
    return path, leaf_node, leaf_action, leaf_level


def expand(tree: _UCTTree, active: torch.Tensor, leaf_node: torch.Tensor, leaf_action: torch.Tensor) -> None:
    """The roots whose selected edge is new step it: ONE ``model_env.step`` over those
    roots' nodes and ONE value-module call on the new non-terminal children (an edge is
    stepped once: the model is treated as deterministic)."""
    t_ = tree
    need = active & ~t_.expanded[t_.rows, leaf_node, leaf_action]
    idx = need.nonzero().squeeze(-1)
    if not idx.numel():
        return
    env, s = t_.model_env, t_.settings
    at, act = leaf_node[idx], leaf_action[idx]
    td = TensorDict({k: t_.nodes[k][idx, at] for k in t_.state_keys}, batch_size=[idx.numel()], device=t_.td_device)
    td.set(env.action_key, encode_actions(t_.all_actions[act], t_.action_spec))
    if s.model_dtype is not None:
        with torch.autocast(t_.device.type, dtype=s.model_dtype):
            nxt = env.step(td).get("next")
    else:
        nxt = env.step(td).get("next")
    r = nxt.get(t_.reward_key).reshape(-1).to(torch.float32)
    t = nxt.get(t_.term_key).reshape(-1).to(torch.bool)
    if r.numel() != idx.numel() or t.numel() != idx.numel():
        raise ValueError(
            f"the model env stepped {idx.numel()} edges but wrote {r.numel()} rewards ({t_.reward_key!r}) and "
            f"{t.numel()} {t_.term_key!r} flags: it must write one of each per row, shape [N, 1]")
    t_.reward[idx, at, act] = r
    t_.terminal[idx, at, act] = t
    t_.expanded[idx, at, act] = True
    t_.solved[idx, at, act] = t | (t_.node_depth[idx, at] + 1 >= t_.limit[idx])
    t_.model_calls[idx] += 1
    alive = (~t).nonzero().squeeze(-1)
    if alive.numel():
        owner, slot = idx[alive], t_.num_nodes[idx[alive]]
        states = nxt.select(*t_.state_keys)[alive]
        for k in t_.state_keys:
            t_.nodes[k][owner, slot] = states.get(k).to(t_.nodes[k].dtype)
        q = t_.leaf_q(states)
        t_.prior_q[owner, slot] = q
        t_.edge_value[owner, slot] = q
        t_.node_value[owner, slot] = q.amax(-1)
        t_.node_depth[owner, slot] = t_.node_depth[owner, at[alive]] + 1
        t_.child[owner, at[alive], act[alive]] = slot
        t_.num_nodes[owner] += 1
        t_.q_min[owner] = torch.minimum(t_.q_min[owner], q.amin(-1))
        t_.q_max[owner] = torch.maximum(t_.q_max[owner], q.amax(-1))


def back_up(tree: _UCTTree, path: list, leaf_level: torch.Tensor) -> None:
    """Along each root's path, deepest level first: ``max`` sets an edge to
    ``r + gamma (1 - t) V(child)`` and ``V(node)`` to the max of its edges (and marks
    solved edges); ``mean`` averages the simulations' returns."""
    rows, gamma, backup = tree.rows, tree.settings.gamma, tree.settings.backup
    ret = torch.zeros(tree.batch, device=tree.device)
    for level in reversed(range(len(path))):
        node, a, live = path[level]
        r, t, ch = tree.reward[rows, node, a], tree.terminal[rows, node, a], tree.child[rows, node, a]
        if backup == "max":
            new = r + gamma * torch.where(t, 0.0, tree.node_value[rows, ch])
        else:
            below = torch.where(level == leaf_level, tree.node_value[rows, ch], ret)
            ret = r + gamma * torch.where(t, 0.0, below)
            tree.value_sum[rows, node, a] += torch.where(live, ret, 0.0)
            new = tree.value_sum[rows, node, a] / (tree.visits[rows, node, a] + 1)
        tree.visits[rows, node, a] += live.to(tree.visits.dtype)
        new = torch.where(live, new, tree.edge_value[rows, node, a])
        tree.edge_value[rows, node, a] = new
        if backup == "max":  # V(node) = max over its edges stays true on the path
            tree.node_value[rows, node] = tree.edge_value[rows, node].amax(-1)
            done = t | (tree.node_depth[rows, ch] >= tree.limit) | tree.solved[rows, ch].all(-1)
            tree.solved[rows, node, a] = torch.where(live & tree.expanded[rows, node, a], done,
                                                     tree.solved[rows, node, a])
        tree.q_min, tree.q_max = torch.minimum(tree.q_min, new), torch.maximum(tree.q_max, new)
    if tree.use_solver:
        tree.root_solved = tree.solved[:, 0].all(-1)


def _result(tree: _UCTTree) -> UCTSearchResult:
    values = tree.edge_value[:, 0].clone()
    root_visits = tree.visits[:, 0].clone()
    if tree.settings.action_rule == "max_value":
        action = pick_with_tie_break(values.double(), root_visits.double())
    else:
        action = pick_with_tie_break(root_visits.double(), values.double())
    out = None
    if tree.settings.return_tree:
        out = {"child": tree.child, "reward": tree.reward, "terminated": tree.terminal, "expanded": tree.expanded,
               "edge_value": tree.edge_value, "visits": tree.visits, "node_depth": tree.node_depth}
    depth = torch.where(torch.arange(tree.capacity, device=tree.device) < tree.num_nodes.unsqueeze(-1),
                        tree.node_depth, 0).amax(-1)
    return UCTSearchResult(values=values, visits=root_visits, action=action, model_calls=tree.model_calls,
                           num_nodes=tree.num_nodes, depth=depth, tree=out)


class UCTSearchPolicy(TreeSearchPolicy):
    """Batched UCT on ``model_env`` as a TorchRL policy, leaves bootstrapped by ``value_module``.

    The contract of :class:`~gats_rl.planners.TreeSearchPolicy` (model env in, value
    module by keys, :meth:`set_keys`, spec checks at construction). Reads the planning
    state keys from a root tensordict of batch ``[B]`` (or ``[]``). Writes:

    * ``action`` (``"action"``): the chosen first action (``action_rule``);
    * ``plan_value`` (``"plan_value"``): the root edges' values ``[B, A]`` (``Xi`` of the
      expanded sub-tree with ``backup="max"``);
    * ``chosen_plan_value`` (``"chosen_plan_value"``): the chosen action's value, ``[B, 1]``
      (``max_a`` of them with ``action_rule="max_value"``);
    * ``visit_count`` (``"visit_count"``): the root edges' visit counts ``[B, A]``;
    * ``model_calls`` (``"model_calls"``): edges stepped per root, ``[B, 1]``.

    Args:
        model_env, value_module, gamma, state_keys, max_tree_bytes, model_dtype: as
            for :class:`~gats_rl.planners.TreeSearchPolicy`.
        num_simulations, max_depth, exploration, c, prior_temperature, backup,
            action_rule, score_module: see :func:`uct_search`.
    """

    @dataclass
    class _AcceptedKeys(TreeSearchPolicy._AcceptedKeys):
        """The keys of :class:`TreeSearchPolicy`, plus ``visit_count`` (default
        ``"visit_count"``) and ``model_calls`` (default ``"model_calls"``)."""

        visit_count: NestedKey = "visit_count"
        model_calls: NestedKey = "model_calls"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        model_env: EnvBase,
        value_module: TensorDictModuleBase,
        *,
        num_simulations: int | torch.Tensor,
        max_depth: int | torch.Tensor,
        gamma: float = 0.99,
        exploration: str = "puct",
        c: float | None = None,
        prior_temperature: float = 1.0,
        backup: str = "max",
        action_rule: str = "max_value",
        score_module: MCTSScore | None = None,
        state_keys: Sequence | None = None,
        max_tree_bytes: int = 4 * 2**30,
        model_dtype: torch.dtype | None = None,
    ):
        check_settings(backup, action_rule, prior_temperature)
        score = score_module if score_module is not None else make_score_module(exploration, c)
        self.exploration, self.c, self.prior_temperature = exploration, c, float(prior_temperature)
        self.backup, self.action_rule = backup, action_rule
        super().__init__(model_env, value_module, depth=max_depth, gamma=gamma, state_keys=state_keys,
                         max_tree_bytes=max_tree_bytes, model_dtype=model_dtype)
        self.score_module = score
        self.num_simulations = num_simulations if isinstance(num_simulations, torch.Tensor) else int(num_simulations)
        self.max_depth = self.depth

    def _sync_keys(self) -> None:
        k = self.tensor_keys
        # The search's settings, bound once (again after set_keys renames the value key).
        self.settings = UCTSettings(
            self.gamma, exploration=self.exploration, c=self.c, prior_temperature=self.prior_temperature,
            backup=self.backup, action_rule=self.action_rule, state_keys=self.state_keys, value_key=k.action_value,
            model_dtype=self.model_dtype, max_tree_bytes=self.max_tree_bytes)
        self.in_keys = list(self.state_keys)
        self.out_keys = [k.action, k.plan_value, k.chosen_plan_value, k.visit_count, k.model_calls]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        root = self._roots(tensordict)
        result = uct_search(root, self.model_env, self.value_module, num_simulations=self.num_simulations,
                            max_depth=self.max_depth, settings=self.settings, score_module=self.score_module)
        shape = tensordict.batch_size
        values = result.values.reshape(*shape, self.num_actions)
        action = encode_actions(result.action, self.action_spec).reshape(*shape, *self.action_spec.shape)
        tensordict.set(k.action, action)
        tensordict.set(k.plan_value, values)
        chosen = result.values.gather(-1, result.action.unsqueeze(-1))
        tensordict.set(k.chosen_plan_value, chosen.reshape(*shape, 1))
        tensordict.set(k.visit_count, result.visits.reshape(*shape, self.num_actions))
        tensordict.set(k.model_calls, result.model_calls.reshape(*shape, 1))
        return tensordict
