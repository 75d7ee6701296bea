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

__all__ = ["EnumeratedModel", "table_search", "tree_nodes", "leaf_edge_table", "draw_leaf_edges",
           "draw_full_leaf_edges", "LeafEdgeSampler", "PlannerForm", "LevelTables", "form_search",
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
    S, A = model.num_states, model.num_actions
    if leaf_values.shape[-2:] != (S, A):
        raise ValueError(f"leaf_values must end in [S, A] = [{S}, {A}], got {tuple(leaf_values.shape)}")
    # A terminal step reads the zero column S: the tree's where(term, 0, V(child)), in one gather.
    child = model.__dict__.get("_padded_child")
    if child is None:  # (cached: the model's table does not change)
        child = model.__dict__["_padded_child"] = torch.where(model.terminated, S, model.next_index.clamp(min=0)).reshape(-1)

    def level(h, padded):  # the tree's back-up, op for op: r + gamma * (0 or V(child))
        return model.reward + gamma * padded.index_select(1, child).reshape(-1, S, A)

    return _dynamic_programming(leaf_values, depth, level)


_SCHEDULES: dict[tuple[int, ...], tuple] = {}


def _schedule(limits: tuple[int, ...]):
    """The index tensors of :func:`_dynamic_programming` for these per-index depths, built
    once per depth tuple (a run's depths never change; building them per call was a
    fifth of a plan): the indices deeper than 0, and per level ``h`` the positions (among
    the indices still going) of those whose tree ends at ``h`` and their indices, and the
    positions that go on below ``h`` (``None`` when all do)."""
    if limits not in _SCHEDULES:
        if len(_SCHEDULES) > 256:  # (a run uses one or two; tests and sweeps many)
            _SCHEDULES.clear()
        rows = [i for i, d in enumerate(limits) if d >= 1]
        levels, current = [], rows
        max_depth = max(limits, default=0)
        for h in range(1, max_depth + 1):
            ending = [j for j, i in enumerate(current) if limits[i] == h]
            going = [j for j, i in enumerate(current) if limits[i] > h]
            levels.append((torch.tensor(ending, dtype=torch.long) if ending else None,
                           torch.tensor([current[j] for j in ending], dtype=torch.long),
                           None if h == max_depth or len(going) == len(current) else torch.tensor(going, dtype=torch.long)))
            current = [current[j] for j in going]
        all_rows = len(rows) == len(limits)
        _SCHEDULES[limits] = (None if all_rows else torch.tensor(rows, dtype=torch.long), levels)
    return _SCHEDULES[limits]


def _dynamic_programming(leaf_values: torch.Tensor, depth, level) -> torch.Tensor:
    """Xi ``[..., S, A]`` of each leading index's depth-``depth`` tree, by ``level(h, V)``
    (``V [N, S + 1]``: ``V_{h-1}`` of the indices still deeper than ``h - 1`` and a zero last
    column, the value below a stop; returns their ``Xi_h [N, S, A]``).
    Level ``h`` is computed only for the indices whose tree reaches it (the study's members
    plan to depths 0 to 10 in one batch)."""
    lead, (S, A) = leaf_values.shape[:-2], leaf_values.shape[-2:]
    limit = torch.as_tensor(depth, dtype=torch.long).expand(lead).reshape(-1)
    if limit.numel() and int(limit.min()) < 0:
        raise ValueError(f"depth must be >= 0, got {depth}")
    leaf = leaf_values if leaf_values.dtype == torch.float64 else leaf_values.to(torch.float32)
    leaf = leaf.reshape(-1, S, A)
    limits = tuple(limit.tolist())
    if max(limits, default=0) == 0:
        return leaf.reshape(*lead, S, A)
    rows, levels = _schedule(limits)
    out = leaf.clone()
    start = leaf if rows is None else leaf.index_select(0, rows)
    padded = start.new_zeros(start.shape[0], S + 1)
    padded[:, :S] = start.amax(-1)
    for h, (ending, ending_rows, going) in enumerate(levels, 1):
        xi = level(h, padded)
        if ending is not None:
            out.index_copy_(0, ending_rows, xi if ending.numel() == xi.shape[0] else xi.index_select(0, ending))
        if h == len(levels):
            break
        if going is not None:
            xi, padded = xi.index_select(0, going), padded.index_select(0, going)
        padded[:, :S] = xi.amax(-1)
    return out.reshape(*lead, S, A)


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


def leaf_edge_table(model: EnumeratedModel, max_depth: int) -> torch.Tensor:
    """Bool ``[max_depth + 1, S, S * A]``: entry ``[d, root]`` marks the transitions
    ``(s, a)`` (flat ``s * A + a``) into the leaves of the depth-``d`` tree below ``root``,
    the edges of its level ``d - 1`` (none for ``d = 0``). Cached on the model: the
    tree's levels do not change, so Dyna-Q draws from this table instead of walking them."""
    cache = model.__dict__.setdefault("_leaf_edges", {})
    if max_depth not in cache:
        S, A = model.num_states, model.num_actions
        roots = torch.arange(S)
        tables = [torch.zeros(S, S * A, dtype=torch.bool)]
        for d in range(1, max_depth + 1):
            nodes = tree_nodes(model, roots, d - 1)  # [S, S]
            tables.append(nodes.unsqueeze(-1).expand(S, S, A).reshape(S, S * A))
        cache[max_depth] = torch.stack(tables)
    return cache[max_depth]


def draw_full_leaf_edges(model: EnumeratedModel, root: torch.Tensor, depth: torch.Tensor, num: int,
                         generator: torch.Generator | None = None) -> torch.Tensor | None:
    """:func:`draw_leaf_edges` where every root's tree has at least ``num`` leaf edges (the
    Goldfish grid's trees always do), as flat transitions ``state * A + action`` ``[n, num]``
    (row ``i`` for root ``i``), from the same random draw; ``None`` when some root has
    fewer, or a depth is 0 (then call :func:`draw_leaf_edges`)."""
    n = root.shape[0]
    depth = torch.as_tensor(depth, dtype=torch.long).expand(n)
    table = leaf_edge_table(model, int(depth.max()) if n else 0)
    counts = model.__dict__.setdefault("_leaf_edge_min", {})
    depths = tuple(sorted(set(depth.tolist())))
    key = (depths, num)
    if key not in counts:  # (over every root of the model, not only these: checked once)
        counts[key] = all(d > 0 and int(table[d].sum(-1).min()) >= num for d in depths)
    if not counts[key]:
        return None
    keys = torch.rand(n, table.shape[-1], generator=generator).masked_fill_(~table[depth, root], -1.0)
    return keys.topk(num, -1).indices


class LeafEdgeSampler:
    """:func:`draw_full_leaf_edges` bound once to fixed roots' depths ``depth`` ``[n]`` and
    ``num`` (Dyna-Q's members in the study): the table lookups done at construction, so a
    draw is one ``torch.rand(n, S * A)``, a mask and a ``topk`` (the same draw, to the bit).
    ``full`` says whether every tree of these depths has ``num`` leaf edges; :meth:`draw`
    also covers trees with fewer (:func:`draw_leaf_edges`' draw, as blocks and a mask)."""

    def __init__(self, model: EnumeratedModel, depth: torch.Tensor, num: int):
        depth = torch.as_tensor(depth, dtype=torch.long).reshape(-1)
        S, A = model.num_states, model.num_actions
        table = leaf_edge_table(model, int(depth.max()) if depth.numel() else 0)
        self.full = all(d > 0 and int(table[d].sum(-1).min()) >= num for d in set(depth.tolist()))
        self.blocked = (~table).reshape(-1, S * A)  # row d * S + root
        self.base, self.num = depth * S, int(num)

    def __call__(self, root: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Flat transitions ``[n, num]`` (row ``i`` for root ``i``); only when ``full``."""
        return self.draw(root, generator)[0]

    def draw(self, root: torch.Tensor, generator: torch.Generator | None = None):
        """``(flat [n, num], valid)``: ``valid`` (bool ``[n, num]``) marks the draws that are
        leaf edges, ``None`` when ``full`` (all are). ``flat[valid]`` in row order is
        :func:`draw_leaf_edges`' draw from the same stream (owner: the row)."""
        keys = torch.rand(root.shape[0], self.blocked.shape[-1], generator=generator)
        blocked = self.blocked.index_select(0, self.base + root)
        keys.masked_fill_(blocked, -1.0)
        top = keys.topk(self.num, -1).indices
        return top, (None if self.full else ~blocked.gather(1, top))


def draw_leaf_edges(model: EnumeratedModel, root: torch.Tensor, depth: torch.Tensor, num: int | None,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dyna-Q's leaf transitions from the table: up to ``num`` of the transitions into the
    leaves of each root's depth-``depth[i]`` tree (the edges of its level ``depth - 1``),
    drawn uniformly without replacement per root (all of them when ``num`` is None).
    Roots of depth 0 get none. Returns ``(owner [P], state [P], action [P])``: the root
    each transition was drawn for, and the transition's state row and action, grouped by
    owner in root order."""
    n, S, A = root.shape[0], model.num_states, model.num_actions
    depth = torch.as_tensor(depth, dtype=torch.long).expand(n)
    edges = leaf_edge_table(model, int(depth.max()) if n else 0)[depth, root]  # [n, S * A]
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
    S, A = leaf_values.shape[-2:]
    max_depth = int(torch.as_tensor(depth).max()) if torch.as_tensor(depth).numel() else 0
    if max_depth > len(tables.child):
        raise ValueError(f"the tables reach depth {len(tables.child)}, not {max_depth}")
    # A stop reads the zero column S (see table_search).
    child = tables.__dict__.get("_padded_child")
    if child is None:  # (cached: the tables do not change)
        child = tables.__dict__["_padded_child"] = [
            torch.where(stop, S, c).reshape(-1) if tables.form.terminal_stop else c.reshape(-1)
            for c, stop in zip(tables.child, tables.stop)]

    def level(h, padded):
        child_value = padded.index_select(1, child[h - 1]).reshape(-1, S, A)
        if tables.form.reward == "after_move":
            return gamma * child_value + tables.bucket[h - 1] + tables.shark[h - 1] - tables.step_cost
        return tables.reward[h - 1] + gamma * child_value

    return _dynamic_programming(leaf_values, depth, level)


def random_among_ties(values: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """A uniform draw among the exactly tied best actions of each row of ``values`` ``[N, A]``
    (``study.form.tie_break: random``), with one ``torch.rand(N, A)`` from ``generator``."""
    keys = torch.rand(values.shape, generator=generator)
    return keys.masked_fill_(values != values.max(-1, keepdim=True).values, -1.0).argmax(-1)
