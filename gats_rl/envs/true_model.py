"""Model-based envs for planning: a TorchRL ``ModelBasedEnvBase`` over a known,
deterministic transition function (the *true* model).

``TrueModelEnv`` lets the GATS planner search with the exact dynamics, as in the
paper's Goldfish study, or with any deterministic simulator a user writes as a
``TensorDictModule``. It is batch-unlocked (``batch_size=[]``): a tree level of any
number of nodes is one ``step`` call.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from gats_rl.conversions import decode_actions
from gats_rl.envs.goldfish import GoldfishEnv, GoldfishLayout
from gats_rl.envs.specs import done_spec

__all__ = ["TrueModelEnv", "GoldfishTrueModel"]


class TrueModelEnv(ModelBasedEnvBase):
    """A deterministic model as a batch-unlocked TorchRL env.

    The ``world_model`` reads the state keys of ``observation_spec`` and ``"action"``,
    and writes the next values of those keys, ``"reward"`` (``[..., 1]``) and
    ``"terminated"`` (bool ``[..., 1]``). This env writes, under ``"next"``, the
    observation keys, ``"reward"``, ``"terminated"``, ``"done"`` (= terminated) and
    ``"truncated"`` (always False: a model has no time limit; the real env's
    truncation stays with the real env).

    Reset returns the state keys found in the input tensordict (so a planner can
    start from any real state) or, when there are none, ``start_state`` expanded to
    the requested batch.

    Args:
        world_model: a ``TensorDictModuleBase`` as above.
        observation_spec: a ``Composite`` of the state keys, with no batch dims.
        action_spec: ``OneHot`` or ``Categorical``, with no batch dims.
        start_state: the state returned by an argument-less reset.
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        observation_spec: Composite,
        action_spec: TensorSpec,
        *,
        start_state: TensorDictBase | None = None,
        device: torch.device | str = "cpu",
    ):
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        if not isinstance(action_spec, (OneHot, Categorical)):
            raise ValueError(f"TrueModelEnv needs a OneHot or Categorical action spec, got {type(action_spec).__name__}")
        self.observation_spec = observation_spec.to(self.device)
        self.action_spec = action_spec.to(self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.full_done_spec = done_spec(device=self.device)
        # The model reads its whole observation back as state: TorchRL's state spec says
        # so, and it is what a planner carries from node to node.
        self.state_spec = self.observation_spec.clone()
        self._state_keys = list(self.observation_spec.keys(True, True))
        self.start_state = None if start_state is None else start_state.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and all(k in tensordict.keys(True, True) for k in self._state_keys):
            out = tensordict.select(*self._state_keys).clone()
        elif self.start_state is not None:
            shape = tensordict.batch_size if tensordict is not None else torch.Size([])
            out = self.start_state.select(*self._state_keys).expand(shape).clone()
        else:
            raise ValueError(
                f"TrueModelEnv.reset needs the state keys {self._state_keys} in its input "
                f"or a start_state; got keys {None if tensordict is None else list(tensordict.keys(True, True))}"
            )
        done = torch.zeros(*out.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # select() is a new tensordict over the same tensors: the model writes into it.
        out = self.world_model(tensordict.select(*self._state_keys, "action"))
        terminated = out.get("terminated").to(torch.bool)
        return TensorDict(
            {
                **{k: out.get(k) for k in self._state_keys},
                "reward": out.get("reward"),
                "terminated": terminated,
                "done": terminated.clone(),
                "truncated": torch.zeros_like(terminated),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    @classmethod
    def from_goldfish(
        cls, layout: GoldfishLayout | GoldfishEnv | None = None, *, action_encoding: str = "categorical",
        device: torch.device | str = "cpu", ensemble_members: int | None = None,
    ) -> TrueModelEnv:
        """The Goldfish gridworld's exact model (pass the real ``GoldfishEnv`` to match its
        action encoding and observation form). Its state keys are ``"observation"``
        (what a Q network reads) and ``"position"`` (the exact state, a transposition key).

        With ``ensemble_members=K`` the state also holds ``"member"`` (int64 ``[1]``,
        carried unchanged), so one tree can plan for the fish of ``K`` independently
        trained agents: merge transpositions on ``["member", "position"]``."""
        observation = "unit"
        if isinstance(layout, GoldfishEnv):
            action_encoding, observation = layout.action_encoding, layout.observation
            layout = layout.layout
        env = GoldfishEnv(layout, action_encoding=action_encoding, device=device, observation=observation)
        model = GoldfishTrueModel(env)
        obs_spec = Composite(observation=env.observation_spec["observation"], position=env.observation_spec["position"])
        start = env.reset().select("observation", "position")
        if ensemble_members is not None:
            obs_spec["member"] = Bounded(0, int(ensemble_members) - 1, shape=(1,), dtype=torch.int64, device=device)
            start["member"] = torch.zeros(1, dtype=torch.int64, device=device)
        return cls(model, obs_spec, env.action_spec, start_state=start, device=device)


class GoldfishTrueModel(TensorDictModuleBase):
    """:meth:`GoldfishLayout.transition` as a tensordict module, for any leading shape.

    Reads ``"position"`` and ``"action"``; writes the next ``"observation"`` and
    ``"position"``, ``"reward"`` (``[..., 1]``) and ``"terminated"`` (``[..., 1]``).
    Written by hand rather than as a ``TensorDictModule`` because the latter passes
    every output through ``TensorDict.from_any``, which looks for pandas on each call
    (~50 us per output here), more than the transition itself costs.
    """

    in_keys = ["position", "action"]
    out_keys = ["observation", "position", "reward", "terminated"]

    def __init__(self, env: GoldfishEnv):
        super().__init__()
        self.layout = env.layout
        self.action_spec = env.action_spec_unbatched
        self.register_buffer("grid", env.layout.terminal_grid(env.device), persistent=False)
        self.register_buffer("scale", env._scale.clone(), persistent=False)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = decode_actions(tensordict.get("action"), self.action_spec)
        nxt, reward, terminated = self.layout.transition(tensordict.get("position"), action, self.grid)
        tensordict.set("observation", nxt.to(torch.float32) / self.scale)
        tensordict.set("position", nxt)
        tensordict.set("reward", reward.unsqueeze(-1))
        tensordict.set("terminated", terminated.unsqueeze(-1))
        return tensordict
