"""GDM + RP as a TorchRL model-based env: what the GATS planner searches on for Atari.

Why not TorchRL's ``WorldModelEnv``: in TorchRL 0.14.1 it expands leaf specs (which
fails on a ``OneHot`` action spec) and has a fixed batch size, so it cannot step a
tree level of arbitrary size. ``ModelBasedEnvBase`` with an empty batch size is
batch-unlocked, so this env builds on it and writes its own ``_step``
(see ``docs/upstream.md``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from gats_rl.conversions import frames_from_gdm
from gats_rl.envs.specs import done_spec

__all__ = ["GATSWorldModelEnv"]


class GATSWorldModelEnv(ModelBasedEnvBase):
    """The learned model of GATS as a batch-unlocked TorchRL env.

    State: ``pixels_key``, a uint8 frame stack ``[..., F, H, W]`` like the real Atari
    env's, so the same Q network reads real and generated states. A step:

    1. ``generator`` reads ``pixels_key`` and ``"action"`` and writes
       ``next_frame_key`` (``[..., H, W]`` or ``[..., 1, H, W]``, in ``[-1, 1]``);
    2. ``reward_predictor`` reads what it needs (e.g. the stack, the action and the
       next frame) and writes ``"reward"`` (the most likely clipped reward, ``[..., 1]``)
       and its class probabilities under ``reward_probs_key``;
    3. the stack is shifted by the generated frame (quantised to uint8);
    4. ``"terminated"`` comes from ``termination`` if given (a module writing a bool
       ``"terminated"``), else is always False (the paper models no episode end).

    Writes under ``"next"``: ``pixels_key``, ``"reward"``, ``reward_probs_key``,
    ``"done"``, ``"terminated"``, ``"truncated"``. Accepts any leading batch shape.

    Args:
        generator, reward_predictor: tensordict modules (their keys are theirs to choose;
            see ``gats_rl.models``).
        action_spec: the real env's action spec (``OneHot`` or ``Categorical``); batch
            dims are dropped.
        frame_shape: ``(F, H, W)`` of the stack (default 4 x 84 x 84).
    """

    def __init__(
        self,
        generator: TensorDictModuleBase,
        reward_predictor: TensorDictModuleBase,
        action_spec: TensorSpec,
        *,
        frame_shape=(4, 84, 84),
        pixels_key="pixels",
        next_frame_key="next_frame",
        reward_probs_key="reward_probs",
        termination: TensorDictModuleBase | None = None,
        num_reward_classes: int = 3,
        device: torch.device | str = "cpu",
    ):
        modules = [generator, reward_predictor] + ([termination] if termination is not None else [])
        super().__init__(TensorDictSequential(*modules), device=device, batch_size=torch.Size([]))
        self.generator, self.reward_predictor, self.termination = generator, reward_predictor, termination
        self.pixels_key, self.next_frame_key, self.reward_probs_key = pixels_key, next_frame_key, reward_probs_key
        n = int(action_spec.space.n) if isinstance(action_spec, (OneHot, Categorical)) else None
        if n is None:
            raise ValueError(f"GATSWorldModelEnv needs a OneHot or Categorical action spec, got {type(action_spec).__name__}")
        # Drop the real env's batch dims: this env is batch-unlocked.
        self.action_spec = OneHot(n, device=self.device) if isinstance(action_spec, OneHot) else Categorical(
            n, device=self.device)
        self.frame_shape = tuple(frame_shape)
        self.num_reward_classes = num_reward_classes
        self.observation_spec = Composite(
            {pixels_key: Bounded(0, 255, shape=self.frame_shape, dtype=torch.uint8, device=self.device),
             reward_probs_key: Bounded(0.0, 1.0, shape=(num_reward_classes,), dtype=torch.float32, device=self.device)},
            device=self.device,
        )
        # What a step reads besides the action, and all a planner carries from node to node.
        self.state_spec = Composite(
            {pixels_key: Bounded(0, 255, shape=self.frame_shape, dtype=torch.uint8, device=self.device)},
            device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.full_done_spec = done_spec(device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # A model has no start state of its own: planning starts from real states.
        if tensordict is not None and self.pixels_key in tensordict.keys():
            pixels = tensordict.get(self.pixels_key).clone()
        else:
            shape = tensordict.batch_size if tensordict is not None else torch.Size([])
            pixels = torch.zeros(*shape, *self.frame_shape, dtype=torch.uint8, device=self.device)
        shape = pixels.shape[: pixels.dim() - len(self.frame_shape)]
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=self.device)
        # No reward has been predicted at a reset: all mass on the middle class (reward 0).
        probs = torch.zeros(*shape, self.num_reward_classes, device=self.device)
        probs[..., self.num_reward_classes // 2] = 1.0
        return TensorDict({self.pixels_key: pixels, self.reward_probs_key: probs, "done": done,
                           "terminated": done.clone(), "truncated": done.clone()}, batch_size=shape, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict.select(self.pixels_key, "action").copy()
        td = self.generator(td)
        td = self.reward_predictor(td)
        frame = td.get(self.next_frame_key)
        if frame.dim() == td.get(self.pixels_key).dim() - 1:
            frame = frame.unsqueeze(-3)
        stack = td.get(self.pixels_key)
        nxt = torch.cat([stack[..., 1:, :, :], frames_from_gdm(frame)], dim=-3)
        reward = td.get("reward").to(torch.float32)
        if reward.shape == tensordict.batch_size:
            reward = reward.unsqueeze(-1)
        if self.termination is not None:
            terminated = self.termination(td).get("terminated").to(torch.bool).reshape(*tensordict.batch_size, 1)
        else:
            terminated = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=self.device)
        out = {
            self.pixels_key: nxt,
            "reward": reward,
            "terminated": terminated,
            "done": terminated.clone(),
            "truncated": torch.zeros_like(terminated),
        }
        out[self.reward_probs_key] = td.get(self.reward_probs_key).to(torch.float32)
        return TensorDict(out, batch_size=tensordict.batch_size, device=self.device)
