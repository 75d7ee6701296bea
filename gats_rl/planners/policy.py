"""The GATS planner as a TorchRL policy: :class:`TreeSearchPolicy` over
:func:`~gats_rl.planners.search.tree_search`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from gats_rl.planners.search import (
    TreeSearchSettings,
    encode_actions,
    num_actions_of,
    planning_state_keys,
    tree_search,
)

__all__ = ["TreeSearchPolicy", "PlanningSwitch"]


class TreeSearchPolicy(TensorDictModuleBase):
    """The GATS planner as a TorchRL policy: a depth-``H`` full tree on ``model_env``,
    leaves bootstrapped by ``value_module``.

    Reads the planning state (:func:`~gats_rl.planners.search.planning_state_keys`: what
    the model env's step reads, plus what the value module reads) from a root
    tensordict of batch ``[B]`` (or ``[]``). Writes, under keys settable with
    :meth:`set_keys` as in TorchRL's losses:

    * ``action`` (default ``"action"``): the argmax of ``Xi`` in the model env's action encoding;
    * ``plan_value`` (``"plan_value"``): ``Xi(x, a)``, ``[B, A]``;
    * ``chosen_plan_value`` (``"chosen_plan_value"``): ``max_a Xi(x, a)``, ``[B, 1]``;
    * ``tree`` (``"search_tree"``, only with ``return_tree=True``): the search's
      per-level transitions (a list of tensordicts, see
      :class:`~gats_rl.planners.search.TreeSearchResult`) as non-tensor data. Stages that
      read it (:class:`~gats_rl.planners.dyna.DynaQStage`) remove it, so it never reaches
      a collector's batch or a replay buffer.

    The value module is read at ``action_value`` (``"action_value"``, ``[N, A]``).

    Args:
        model_env: batch-unlocked TorchRL env used as the model (true or learned). Its
            action spec must match the value module's number of actions.
        value_module: a ``QValueActor`` or any module writing ``action_value``. Its
            ``in_keys`` must be among the model env's state or observation keys.
        depth: tree depth ``H`` (0 = greedy Q), or one depth per root (int64 ``[B]``).
        gamma: discount.
        state_keys: override the planning state keys.
        transposition_key: opt-in exact merge of equal states per level.
        chunk_size: cap on nodes per model call.
        max_tree_bytes: node-budget guard (see :func:`~gats_rl.planners.search.tree_search`).
        return_tree: write the tree under the ``tree`` key.
        model_dtype: autocast dtype for the model env (see :func:`~gats_rl.planners.search.tree_search`).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the planner reads and writes; change them with :meth:`TreeSearchPolicy.set_keys`.

        Attributes:
            action: where the chosen action is written. Defaults to ``"action"``.
            action_value: what the value module writes. Defaults to ``"action_value"``.
            plan_value: ``Xi(x, a)``. Defaults to ``"plan_value"``.
            chosen_plan_value: ``max_a Xi``. Defaults to ``"chosen_plan_value"``.
            tree: the search tree (with ``return_tree``). Defaults to ``"search_tree"``.
        """

        action: NestedKey = "action"
        action_value: NestedKey = "action_value"
        plan_value: NestedKey = "plan_value"
        chosen_plan_value: NestedKey = "chosen_plan_value"
        tree: NestedKey = "search_tree"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        model_env: EnvBase,
        value_module: TensorDictModuleBase,
        *,
        depth: int | torch.Tensor,
        gamma: float = 0.99,
        state_keys: Sequence | None = None,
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
        self.state_keys = list(state_keys) if state_keys is not None else planning_state_keys(model_env, value_module)
        self.transposition_key = transposition_key
        self.chunk_size = chunk_size
        self.max_tree_bytes = max_tree_bytes
        self.return_tree = return_tree
        self.model_dtype = model_dtype
        self.action_spec = model_env.full_action_spec[model_env.action_key]
        self.num_actions = num_actions_of(self.action_spec)
        self._check_value_module_actions()
        self.tensor_keys = self._AcceptedKeys()
        self._sync_keys()

    def _check_value_module_actions(self) -> None:
        """A value module with a spec of its own (a ``QValueActor``) must score the model env's actions."""
        spec = getattr(self.value_module, "spec", None)
        if spec is None or "action" not in getattr(spec, "keys", lambda: ())():
            return
        if spec["action"] is None:  # (a QValueActor built without a spec: nothing to check)
            return
        n = int(spec["action"].space.n)
        if n != self.num_actions:
            raise ValueError(
                f"the value module scores {n} actions, but the model env {type(self.model_env).__name__} has "
                f"{self.num_actions} (action spec {self.action_spec})"
            )

    def set_keys(self, **kwargs) -> TreeSearchPolicy:
        """Renames the keys the planner reads and writes (names: those of ``_AcceptedKeys``)."""
        names = {f.name for f in fields(self._AcceptedKeys)}
        bad = sorted(set(kwargs) - names)
        if bad:
            raise ValueError(f"TreeSearchPolicy.set_keys: unknown key name(s) {bad}; accepted: {sorted(names)}")
        for name, key in kwargs.items():
            setattr(self.tensor_keys, name, key)
        self._sync_keys()
        return self

    def _sync_keys(self) -> None:
        k = self.tensor_keys
        # The search's settings, bound once (again after set_keys renames the value key).
        self.settings = TreeSearchSettings(
            self.gamma, state_keys=self.state_keys, value_key=k.action_value, transposition_key=self.transposition_key,
            chunk_size=self.chunk_size, max_tree_bytes=self.max_tree_bytes, return_levels=self.return_tree,
            model_dtype=self.model_dtype)
        self.in_keys = list(self.state_keys)
        self.out_keys = [k.action, k.plan_value, k.chosen_plan_value] + ([k.tree] if self.return_tree else [])

    @staticmethod
    def _roots(tensordict: TensorDictBase) -> TensorDictBase:
        """The input as roots of batch ``[B]``: an unbatched state is one root, a batch of
        any shape is flattened (the outputs are reshaped back)."""
        root = tensordict.unsqueeze(0) if tensordict.batch_dims == 0 else tensordict
        return root.reshape(-1) if root.batch_dims != 1 else root

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        root = self._roots(tensordict)
        result = tree_search(root, self.model_env, self.value_module, depth=self.depth, settings=self.settings)
        shape = tensordict.batch_size
        values = result.values.reshape(*shape, self.num_actions)
        action = encode_actions(result.action, self.action_spec).reshape(*shape, *self.action_spec.shape)
        tensordict.set(k.action, action)
        tensordict.set(k.plan_value, values)
        tensordict.set(k.chosen_plan_value, values.max(-1, keepdim=True).values)
        if self.return_tree:
            tensordict.set_non_tensor(k.tree, result.levels)
        return tensordict


class PlanningSwitch(TensorDictModuleBase):
    """Acts with ``q`` until the switch is on, then with ``planner`` (same keys): the
    authors' code plans only after a warm-up (``planner.start_frames``).

    Reads what ``planner`` reads; writes ``planner.out_keys`` on both branches, so that a
    collector, which fixes its batch's keys from one policy call at construction, keeps
    the planner's outputs once planning starts. Before it does, each planner key of
    ``warmup_values`` is filled from a key ``q`` writes, ``(source, how)`` with ``how``
    ``"copy"``, ``"zeros"`` or ``"zeros_long"``: by default ``plan_value`` and
    ``optimistic_value`` hold Q (the depth-0 tree, no bonus), ``chosen_plan_value`` max Q,
    and UCT's ``visit_count`` and ``model_calls`` zeros. Planner keys that no entry maps
    (the ``search_tree`` of Dyna-Q, which its stage removes) are left out.

    The switch is the bool buffer ``active`` (set it with :meth:`set_active`), so that it
    travels with the weights to collector workers in other processes; or, when given,
    the callable ``ready()`` (in this process only)."""

    DEFAULT_WARMUP_VALUES = {"plan_value": ("action_value", "copy"),
                             "chosen_plan_value": ("chosen_action_value", "copy"),
                             "optimistic_value": ("action_value", "copy"), "visit_count": ("action_value", "zeros"),
                             "model_calls": ("chosen_action_value", "zeros_long")}

    def __init__(self, q: TensorDictModuleBase, planner: TensorDictModuleBase, ready=None,
                 warmup_values: dict | None = None):
        super().__init__()
        self.q, self.planner, self.ready = q, planner, ready
        self.register_buffer("active", torch.zeros((), dtype=torch.bool))
        self.in_keys, self.out_keys = planner.in_keys, planner.out_keys
        mapping = self.DEFAULT_WARMUP_VALUES if warmup_values is None else warmup_values
        self.warmup_values = {k: tuple(v) for k, v in mapping.items() if k in self.out_keys and k not in q.out_keys}
        bad = {k: v for k, v in self.warmup_values.items() if len(v) != 2 or v[1] not in ("copy", "zeros", "zeros_long")}
        if bad:
            raise ValueError(f"warmup_values entries must be (source key, 'copy' | 'zeros' | 'zeros_long'), got {bad}")

    def set_active(self, on: bool) -> None:
        self.active.fill_(bool(on))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        on = self.ready() if self.ready is not None else bool(self.active)
        if on:
            return self.planner(tensordict)
        tensordict = self.q(tensordict)
        for key, (source, how) in self.warmup_values.items():
            value = tensordict.get(source)
            if how == "copy":
                value = value.clone()
            else:
                value = torch.zeros_like(value, dtype=torch.long if how == "zeros_long" else None)
            tensordict.set(key, value)
        return tensordict
