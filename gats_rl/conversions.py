"""Frame and action conversions, in one place.

* Frames: the envs' and replay buffers' uint8 ``0..255`` and the GDM's float ``[-1, 1]``
  (:func:`frames_to_gdm`, :func:`frames_from_gdm`).
* Discrete actions in a spec's encoding, through the spec's own conversions
  (:func:`encode_actions`, :func:`decode_actions`, :func:`num_actions_of`), and the
  one-hot action inputs of the GDM and the reward predictor (:func:`action_to_one_hot`,
  :func:`action_sequence`).

Shared by the envs, the planners, the models and the value learners, so each reads and
writes a frame or an action the way the others do, without writing the conversion again.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.data import Categorical, OneHot, TensorSpec

__all__ = ["frames_to_gdm", "frames_from_gdm", "encode_actions", "decode_actions", "num_actions_of",
           "action_to_one_hot", "action_sequence"]


def encode_actions(index: torch.Tensor, spec: TensorSpec) -> torch.Tensor:
    """Action indices ``[N]`` in the encoding of ``spec`` (one-hot or categorical, no batch
    dims), through the spec's own conversion (``Categorical.to_one_hot``)."""
    if isinstance(spec, OneHot):
        return spec.to_categorical_spec().to_one_hot(index).to(spec.dtype)
    if isinstance(spec, Categorical) and spec.shape in (torch.Size([]), torch.Size([1])):
        return index.to(spec.dtype).reshape(*index.shape, *spec.shape)
    raise ValueError(
        f"the planner enumerates a single discrete action: it needs a OneHot or Categorical action spec of "
        f"shape () or (1,), got {type(spec).__name__} of shape {tuple(spec.shape)}"
    )


def decode_actions(action: torch.Tensor, spec: TensorSpec) -> torch.Tensor:
    """The categorical index of ``action`` in the encoding of ``spec`` (``OneHot.to_categorical``)."""
    if isinstance(spec, OneHot):
        return spec.to_categorical(action)
    if spec.shape == torch.Size([1]):
        return action.squeeze(-1).long()
    return action.long()


def num_actions_of(spec: TensorSpec) -> int:
    """The number of actions of a discrete (``OneHot`` or ``Categorical``) spec."""
    if isinstance(spec, (OneHot, Categorical)):
        return int(spec.space.n)
    raise ValueError(f"the planner needs a discrete (OneHot or Categorical) action spec, got {type(spec).__name__}")


def frames_to_gdm(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames in [0, 255] -> float32 in [-1, 1]; floating point input is returned
    as is (assumed to be in [-1, 1] already, e.g. the generator's own output)."""
    if frames.dtype == torch.uint8:
        return frames.float().div_(127.5).sub_(1.0)
    if not frames.is_floating_point():
        raise TypeError(f"frames must be uint8 in [0, 255] or float in [-1, 1], got {frames.dtype}")
    return frames


def frames_from_gdm(frames: torch.Tensor) -> torch.Tensor:
    """float frames in [-1, 1] -> uint8 in [0, 255] (rounded, clamped), the replay/DQN
    format; uint8 input is returned as is."""
    if frames.dtype == torch.uint8:
        return frames
    return frames.detach().add(1.0).mul_(127.5).round_().clamp_(0, 255).to(torch.uint8)


def action_to_one_hot(action: torch.Tensor, num_actions: int, encoding: str = "auto") -> torch.Tensor:
    """Float one-hot actions ``[..., num_actions]``.

    ``encoding="auto"`` reads integer tensors as categorical indices (the
    ``Categorical`` spec's int64) and bool/float tensors as one-hot (the ``OneHot``
    spec's bool), which cannot be told apart by shape alone (a ``[B, k]`` categorical
    sequence has the shape of a ``[B, A]`` one-hot action when ``k == A``). Pass
    ``"categorical"`` or ``"one_hot"`` to force either reading, e.g. for int64 one-hot.
    """
    if encoding == "auto":
        encoding = "one_hot" if (action.dtype == torch.bool or action.is_floating_point()) else "categorical"
    if encoding == "one_hot":
        if action.shape[-1] != num_actions:
            raise ValueError(f"one-hot action has {action.shape[-1]} entries, expected {num_actions}")
        return action.float()
    if encoding != "categorical":
        raise ValueError(f"encoding must be 'auto', 'categorical' or 'one_hot', got {encoding!r}")
    return nn.functional.one_hot(action.long(), num_actions).float()


def action_sequence(action: torch.Tensor, num_actions: int, seq_len: int, batch_shape: torch.Size,
                encoding: str = "auto") -> torch.Tensor:
    """Any action layout -> flat one-hot action sequence ``[*batch, seq_len * A]``.

    Accepts categorical ``[*B]``, ``[*B, 1]`` or ``[*B, L]`` and one-hot ``[*B, A]`` or
    ``[*B, L, A]``.
    """
    one_hot = action_to_one_hot(action, num_actions, encoding)
    # A categorical [*B, 1] action (TorchRL's "action" with a trailing singleton) gives
    # [*B, 1, A]; a plain [*B] one gives [*B, A]. Both flatten the same way.
    return one_hot.reshape(*batch_shape, seq_len * num_actions)
