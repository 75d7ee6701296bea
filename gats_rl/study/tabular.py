"""The full-tree search on an enumerable deterministic model, by table.

When a model env has finitely many states (the Goldfish grid has 100), stepping it
once over every ``(state, action)`` gives its whole transition table. The depth-``H``
full tree of :func:`~gats_rl.planners.tree_search` with the transposition merge is
then dynamic programming over that table, for every state at once:

    V_0(s) = max_a Q(s, a)
    Xi_h(s, a) = r(s, a) + gamma * (1 - term(s, a)) * V_{h-1}(next(s, a)),   V_h(s) = max_a Xi_h(s, a)

``Xi_H`` is the tree's root values for every root state; the arithmetic is the tree's
back-up, in the same order, so the two agree to the last bit when they read the same
Q values (``tests/planners/test_tabular.py`` checks Xi and the actions against
``tree_search`` on ``TrueModelEnv``). A level costs a few tensor ops over ``[S, A]``
whatever the depth, where the tree pays TensorDict and env overhead per level and
per call; and the table of Xi serves every step until Q changes.

Written by hand: TorchRL has no planner over an enumerated model (its
``ModelBasedEnvBase`` only steps).

:func:`tree_nodes` gives the states of the tree's level ``d`` below each root (the
nodes the merged tree expands there), which is what Dyna-Q's leaf strategy draws
its transitions from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from gats_rl.conversions import encode_actions, num_actions_of
from gats_rl.planners.search import planning_state_keys, unique_rows

__all__ = ["EnumeratedModel", "table_search", "tree_nodes", "draw_leaf_edges"]


@dataclass
class EnumeratedModel:
    """A deterministic model env stepped once over a finite set of states.

    ``states`` (``[S]``, the env's state keys), ``next_index`` (int64 ``[S, A]``: row of
    the next state in ``states``, ``-1`` where the step terminates into a state outside
    the set), ``reward`` (float32 ``[S, A]``), ``terminated`` (bool ``[S, A]``) and
    ``key`` (the state key that identifies a state, e.g. ``"position"``).
    """

    states: TensorDictBase
    next_index: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    key: object

    @property
    def num_states(self) -> int:
        return self.next_index.shape[0]

    @property
    def num_actions(self) -> int:
        return self.next_index.shape[1]

    @classmethod
    def from_env(cls, model_env: EnvBase, states: TensorDictBase, key="position",
                 state_keys: Sequence | None = None) -> EnumeratedModel:
        """Steps ``model_env`` (batch-unlocked) once over every state of ``states`` ``[S]``
        and action. Raises ``ValueError`` when a non-terminal step leads outside
        ``states``, or when two states share a ``key``."""
        if states.batch_dims != 1:
            raise ValueError(f"states must have batch [S], got {tuple(states.batch_size)}")
        spec = model_env.full_action_spec[model_env.action_key]
        A = num_actions_of(spec)
        S = states.shape[0]
        state_keys = list(state_keys or planning_state_keys(model_env))
        rows = states.select(*state_keys)[torch.arange(S).repeat_interleave(A)]
        rows.set(model_env.action_key, encode_actions(torch.arange(A).repeat(S), spec))
        nxt = model_env.step(rows).get("next")
        term_key = "terminated" if "terminated" in model_env.full_done_spec.keys() else model_env.done_key
        reward = nxt.get(model_env.reward_key).reshape(S, A).to(torch.float32)
        terminated = nxt.get(term_key).reshape(S, A).to(torch.bool)
        index = _lookup(states.get(key).reshape(S, -1), nxt.get(key).reshape(S * A, -1), check_unique=True)
        index = index.reshape(S, A)
        escaped = (index < 0) & ~terminated
        if escaped.any():
            s, a = escaped.nonzero()[0].tolist()
            raise ValueError(
                f"the state set is not closed under the model: state {states.get(key)[s].tolist()} with action {a} "
                f"leads to {nxt.get(key).reshape(S, A, -1)[s, a].tolist()}, which is not among the {S} states"
            )
        return cls(states=states, next_index=index, reward=reward, terminated=terminated, key=key)

    def adjacency(self) -> torch.Tensor:
        """``[S, S]`` float: 1 where some action steps from ``s`` to ``s'`` without terminating."""
        if getattr(self, "_adjacency", None) is None:
            S = self.num_states
            live = ~self.terminated
            src = torch.arange(S).unsqueeze(-1).expand_as(self.next_index)[live]
            adj = torch.zeros(S, S)
            adj[src, self.next_index[live]] = 1.0
            self._adjacency = adj
        return self._adjacency

    def index_of(self, key_values: torch.Tensor) -> torch.Tensor:
        """Rows in ``states`` of the states with these ``key`` values (``[N, ...]``); ``-1`` if absent."""
        return _lookup(self.states.get(self.key).reshape(self.num_states, -1), key_values.reshape(key_values.shape[0], -1))


def _lookup(table: torch.Tensor, query: torch.Tensor, check_unique: bool = False) -> torch.Tensor:
    """Row of each ``query`` row in ``table`` (``-1`` if absent), by one ``unique`` over both."""
    S = table.shape[0]
    num, inverse = unique_rows(torch.cat([table, query.to(table.dtype)], 0))
    if check_unique and torch.unique(inverse[:S]).numel() != S:
        raise ValueError("two states of the set share a key value: the key must identify a state")
    row = torch.full((num,), -1, dtype=torch.long)
    row[inverse[:S]] = torch.arange(S)
    return row[inverse[S:]]


def table_search(model: EnumeratedModel, leaf_values: torch.Tensor, depth: int | torch.Tensor,
                 gamma: float) -> torch.Tensor:
    """Xi of the depth-``depth`` full tree from every state: ``[..., S, A]``.

    Args:
        model: the enumerated model.
        leaf_values: ``Q(s, a)`` for every state ``[..., S, A]`` (e.g. ``[K, S, A]``: one
            table per ensemble member).
        depth: the tree depth, or one per leading index (int64 ``[...]``, e.g. per member).
        gamma: the discount.
    """
    lead = leaf_values.shape[:-2]
    limit = torch.as_tensor(depth, dtype=torch.long).expand(lead) if not isinstance(depth, int) else None
    max_depth = int(depth) if limit is None else (int(limit.max()) if limit.numel() else 0)
    if max_depth < 0 or (limit is not None and limit.numel() and int(limit.min()) < 0):
        raise ValueError(f"depth must be >= 0, got {depth}")
    S, A = model.num_states, model.num_actions
    if leaf_values.shape[-2:] != (S, A):
        raise ValueError(f"leaf_values must end in [S, A] = [{S}, {A}], got {tuple(leaf_values.shape)}")
    leaf_values = leaf_values.to(torch.float32)
    nxt = model.next_index.clamp(min=0).reshape(-1)
    out = leaf_values
    value = leaf_values.max(-1).values
    for h in range(1, max_depth + 1):
        # The tree's back-up, op for op: r + gamma * where(term, 0, V(child)).
        cont = torch.where(model.terminated, 0.0, value[..., nxt].reshape(*lead, S, A))
        xi = model.reward + gamma * cont
        out = xi if limit is None else torch.where((limit == h)[..., None, None], xi, out)
        value = xi.max(-1).values
    return out


def tree_nodes(model: EnumeratedModel, root: torch.Tensor, level: int | torch.Tensor) -> torch.Tensor:
    """Which states are nodes of level ``level`` of the merged tree below each root:
    bool ``[N, S]`` for roots ``root`` (state rows ``[N]``), ``level`` an int or one per root.

    Level 0 is the root; level ``d + 1`` holds the states reached from level ``d`` by a
    step that does not terminate (terminal children are not expanded)."""
    S = model.num_states
    n = root.shape[0]
    levels = torch.as_tensor(level, dtype=torch.long).expand(n)
    adj = model.adjacency()
    front = torch.nn.functional.one_hot(root, S).to(torch.float32)
    out = front.bool() & (levels == 0).unsqueeze(-1)
    for d in range(1, int(levels.max()) + 1 if n else 1):
        front = ((front @ adj) > 0).to(torch.float32)
        out = torch.where((levels == d).unsqueeze(-1), front.bool(), out)
    return out


def draw_leaf_edges(model: EnumeratedModel, root: torch.Tensor, depth: torch.Tensor, num: int | None,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dyna-Q's leaf transitions from the table: up to ``num`` of the transitions into the
    leaves of each root's depth-``depth[i]`` tree (the edges of its level ``depth - 1``),
    drawn uniformly without replacement per root (all of them when ``num`` is None).
    Roots of depth 0 get none. Returns ``(owner [P], state [P], action [P])``: the root
    each transition was drawn for, and the transition's state row and action."""
    n, S, A = root.shape[0], model.num_states, model.num_actions
    depth = torch.as_tensor(depth, dtype=torch.long).expand(n)
    nodes = tree_nodes(model, root, (depth - 1).clamp(min=0)) & (depth > 0).unsqueeze(-1)
    edges = nodes.unsqueeze(-1).expand(n, S, A).reshape(n, S * A)
    if num is None or num >= S * A:
        owner, flat = edges.nonzero(as_tuple=True)
    else:
        # Random keys, the non-edges pushed below every edge: the top `num` per root are a
        # uniform draw without replacement among its edges.
        keys = torch.rand(n, S * A, generator=generator).masked_fill_(~edges, -1.0)
        top = keys.topk(num, -1).indices
        valid = edges.gather(1, top)
        owner = torch.arange(n).unsqueeze(-1).expand_as(top)[valid]
        flat = top[valid]
    return owner, flat // A, flat % A
