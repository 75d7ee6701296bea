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

__all__ = ["EnumeratedModel", "table_search", "tree_nodes", "draw_leaf_edges", "PlannerForm", "LevelTables", "form_search",
           "random_among_ties"]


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
    leaf_values = leaf_values if leaf_values.dtype == torch.float64 else leaf_values.to(torch.float32)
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


@dataclass(frozen=True)
class PlannerForm:
    """How the study's full tree imagines a step (``study.form.planner_*``).

    The defaults are the study's form: the true model's own step, reward and termination.
    The authors' notebook's ``recurs`` (``synthetic/Grid.ipynb``;
    ``../shared/notes/goldfish-notebook.md``) is ``PlannerForm("after_move", False,
    "remaining_depth")``:

    * ``reward="after_move"``: a step pays the reward of the imagined cell *after* the move
      (bucket or shark, and the life cost always), whatever the real env's timing;
    * ``terminal_stop=False``: the tree expands below the bucket and the sharks (an imagined
      fish at the bucket that bumps a wall is paid again at every further level);
    * ``y_clamp="remaining_depth"``: a move along y is clamped to ``[0, h - 1]`` with ``h``
      the tree's remaining depth, not the grid's height (the notebook's bug); moves along x
      are clamped to the grid.
    """

    reward: str = "model"
    terminal_stop: bool = True
    y_clamp: str = "grid"

    def __post_init__(self):
        if self.reward not in ("model", "after_move"):
            raise ValueError(f"planner reward must be 'model' or 'after_move', got {self.reward!r}")
        if self.y_clamp not in ("grid", "remaining_depth"):
            raise ValueError(f"planner y_clamp must be 'grid' or 'remaining_depth', got {self.y_clamp!r}")

    @property
    def is_model(self) -> bool:
        """True for the true model's own step (what :func:`table_search` computes)."""
        return self == PlannerForm()

    @classmethod
    def notebook(cls) -> PlannerForm:
        return cls("after_move", False, "remaining_depth")


@dataclass
class LevelTables:
    """The imagined step at each remaining depth ``h = 1..max_depth`` of a Goldfish tree in
    a :class:`PlannerForm`: ``child[h - 1]`` (int64 ``[S, A]``, rows of
    ``layout.all_cells()``), ``reward[h - 1]`` (float32 ``[S, A]``, the model's reward, for
    ``reward="model"``), ``bucket[h - 1]`` / ``shark[h - 1]`` (float32 ``[S, A]``: the bucket's
    and the shark's reward where the imagined cell is one, else 0, for
    ``reward="after_move"``), ``stop[h - 1]`` (bool ``[S, A]``: no value below this step)
    and ``step_cost``. Built by :meth:`from_layout`; read by :func:`form_search`."""

    form: PlannerForm
    child: list
    reward: list
    bucket: list
    shark: list
    stop: list
    step_cost: float

    @classmethod
    def from_layout(cls, layout, form: PlannerForm, max_depth: int) -> LevelTables:
        if form.y_clamp == "remaining_depth" and max_depth > layout.height:
            raise ValueError(f"the notebook's y-clamp to [0, h - 1] leaves the {layout.width}x{layout.height} grid "
                             f"below a remaining depth h > {layout.height}; got depth {max_depth}")
        cells = layout.all_cells()
        deltas = torch.as_tensor(layout.action_deltas)
        grid = layout.terminal_grid()
        S, A = cells.shape[0], deltas.shape[0]
        cols = torch.arange(A)
        rows = cells.repeat_interleave(A, 0)
        model_next, model_reward, model_term = layout.transition(rows, cols.repeat(S), grid)
        out = {k: [] for k in ("child", "reward", "bucket", "shark", "stop")}
        for h in range(1, max_depth + 1):
            raw = cells.unsqueeze(1) + deltas.unsqueeze(0)  # [S, A, 2]
            y_max = (h - 1) if form.y_clamp == "remaining_depth" else layout.height - 1
            moves_y = (deltas[:, 1] != 0).unsqueeze(0)
            x = raw[..., 0].clamp(0, layout.width - 1)
            y = torch.where(moves_y, raw[..., 1].clamp(0, y_max), cells[:, 1].unsqueeze(1).expand(S, A))
            child = x * layout.height + y
            code = grid[x, y]
            if form.reward == "after_move":
                reward = None
                stop = code != 0
            else:
                reward = model_reward.reshape(S, A)
                stop = model_term.reshape(S, A)
                if form.y_clamp == "grid":  # the model's own step
                    child = layout.cell_index(model_next).reshape(S, A)
            out["child"].append(child)
            out["reward"].append(reward)
            out["bucket"].append(torch.where(code == 1, float(layout.bucket_reward), 0.0))
            out["shark"].append(torch.where(code == -1, float(layout.shark_reward), 0.0))
            out["stop"].append(stop if form.terminal_stop else torch.zeros_like(stop))
        return cls(form=form, step_cost=float(layout.step_cost), **out)


def form_search(tables: LevelTables, leaf_values: torch.Tensor, depth: torch.Tensor, gamma: float) -> torch.Tensor:
    """:func:`table_search` with the imagined step of ``tables`` at each remaining depth:
    ``Xi [..., S, A]`` of the depth-``depth`` tree (one depth per leading index) from
    every state, dynamic programming over (state, remaining depth):

        V_0(s) = max_a Q(s, a)
        Xi_h(s, a) = R_h(s, a) + gamma * (1 - stop_h(s, a)) * V_{h-1}(child_h(s, a))

    With ``reward="after_move"`` the sum is taken in the notebook's order,
    ``((gamma * V + bucket) + shark) - step_cost``, so that its values agree with the
    notebook's ``recurs`` to the last bit."""
    lead = leaf_values.shape[:-2]
    S, A = leaf_values.shape[-2:]
    limit = torch.as_tensor(depth, dtype=torch.long).expand(lead)
    max_depth = int(limit.max()) if limit.numel() else 0
    if max_depth > len(tables.child):
        raise ValueError(f"the tables reach depth {len(tables.child)}, not {max_depth}")
    out = leaf_values = leaf_values if leaf_values.dtype == torch.float64 else leaf_values.to(torch.float32)
    value = leaf_values.max(-1).values
    for h in range(1, max_depth + 1):
        child_value = value[..., tables.child[h - 1].reshape(-1)].reshape(*lead, S, A)
        if tables.form.terminal_stop:
            child_value = torch.where(tables.stop[h - 1], 0.0, child_value)
        if tables.form.reward == "after_move":
            xi = gamma * child_value + tables.bucket[h - 1] + tables.shark[h - 1] - tables.step_cost
        else:
            xi = tables.reward[h - 1] + gamma * child_value
        out = torch.where((limit == h)[..., None, None], xi, out)
        value = xi.max(-1).values
    return out


def random_among_ties(values: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """A uniform draw among the exactly tied best actions of each row of ``values`` ``[N, A]``
    (``study.form.tie_break: random``), with one ``torch.rand(N, A)`` from ``generator``."""
    keys = torch.rand(values.shape, generator=generator)
    return keys.masked_fill_(values != values.max(-1, keepdim=True).values, -1.0).argmax(-1)
