"""Q networks for DQN / Double DQN, as TensorDict modules with configurable keys.

Both are built from TorchRL's ``ConvNet``/``MLP`` and wrapped in TorchRL's
``QValueActor``, so they write ``"action_value"``, ``"chosen_action_value"`` and
``"action"`` and plug straight into ``DQNLoss``, ``EGreedyModule`` and
the tree-search planner, which reads ``"action_value"`` at the leaves.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, OneHot, TensorSpec
from torchrl.modules import MLP, ConvNet, QValueActor

__all__ = ["NatureCNN", "make_nature_q_network", "make_mlp_q_network", "q_actor"]


class NatureCNN(nn.Module):
    """The Q network of Mnih et al. (2015): 3 conv layers (32x8x8/4, 64x4x4/2,
    64x3x3/1), a 512-unit hidden layer, one output per action.

    Takes uint8 frame stacks ``[..., C, 84, 84]`` (kept uint8 in replay to save 4x
    memory) and scales them to [0, 1] itself; float input is used as is.
    """

    def __init__(self, num_actions: int, in_channels: int = 4, frame_size: int = 84):
        super().__init__()
        self.features = ConvNet(
            in_features=in_channels,
            num_cells=[32, 64, 64],
            kernel_sizes=[8, 4, 3],
            strides=[4, 2, 1],
            activation_class=nn.ReLU,
        )
        with torch.no_grad():
            n_flat = self.features(torch.zeros(1, in_channels, frame_size, frame_size)).shape[-1]
        self.head = MLP(in_features=n_flat, out_features=num_actions, num_cells=[512], activation_class=nn.ReLU)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.dtype == torch.uint8:
            pixels = pixels.float().div_(255.0)
        return self.head(self.features(pixels))


def q_actor(
    net: nn.Module,
    action_spec: TensorSpec,
    *,
    in_keys: Sequence = ("observation",),
    action_value_key="action_value",
    action_key="action",
) -> QValueActor:
    """Wraps ``net`` (observation -> one value per action) into a ``QValueActor``.

    ``action_spec`` is the env's action spec; its encoding (categorical or one-hot)
    decides the action's encoding.
    """
    spec = action_spec
    space = "one_hot" if isinstance(spec, OneHot) else "categorical"
    module = TensorDictModule(net, in_keys=list(in_keys), out_keys=[action_value_key])
    return QValueActor(
        module,
        in_keys=list(in_keys),
        spec=Composite({action_key: _unbatched(spec)}),
        action_space=space,
        action_value_key=action_value_key,
        action_key=action_key,
    )


def _unbatched(spec: TensorSpec) -> TensorSpec:
    """The spec of one env's action (no batch dims), as Q modules expect."""
    if isinstance(spec, OneHot):
        return spec[(0,) * (spec.ndim - 1)] if spec.ndim > 1 else spec
    return spec[(0,) * spec.ndim] if spec.ndim > 0 else spec


def make_nature_q_network(action_spec: TensorSpec, *, in_keys=("pixels",), num_actions: int | None = None,
                          **keys) -> QValueActor:
    """Nature-CNN ``QValueActor`` for 84x84x4 uint8 frame stacks."""
    n = num_actions or _num_actions(action_spec)
    return q_actor(NatureCNN(n), action_spec, in_keys=in_keys, **keys)


def make_mlp_q_network(action_spec: TensorSpec, *, in_features: int, num_cells: Sequence[int] = (50,),
                       activation: str = "relu", in_keys=("observation",), **keys) -> QValueActor:
    """MLP ``QValueActor`` (the Goldfish study uses 2 -> 50 -> 4)."""
    act = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}[activation]
    net = MLP(in_features=in_features, out_features=_num_actions(action_spec), num_cells=list(num_cells),
              activation_class=act)
    return q_actor(net, action_spec, in_keys=in_keys, **keys)


def _num_actions(spec: TensorSpec) -> int:
    return int(spec.space.n)
