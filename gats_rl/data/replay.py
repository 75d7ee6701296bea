"""Replay buffers for DQN-style training, on TorchRL storages.

Frame stacks are stored as uint8. A stored transition would hold two 4-frame
stacks (``pixels`` and ``("next", "pixels")``) that share 3 frames;
:class:`CompactNextFrames` keeps only the newest frame of the next stack and
rebuilds the stack at sample time, storing 5 frames per transition instead of 8.
(TorchRL's ``CatFrames`` can rebuild stacks from single frames only with a slice
sampler over trajectories, which uniform DQN sampling does not use.)
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

__all__ = ["CompactNextFrames", "make_replay_buffer"]


class CompactNextFrames(Transform):
    """Replay-buffer transform: stores ``("next", key)[..., -1:, :, :]`` as
    ``("next", key + "_newest")`` on write and rebuilds ``("next", key)`` as
    ``cat(key[..., 1:, :, :], newest)`` on sample.

    Valid because the next stack of a transition is always the current stack shifted
    by one frame, terminal steps included (TorchRL writes the post-reset
    observation to the root of the following step, not to ``"next"``).
    """

    def __init__(self, key: str = "pixels", frame_dim: int = -3):
        super().__init__(in_keys=[key], out_keys=[key])
        self.key = key
        self.frame_dim = frame_dim

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict.get(("next", self.key), None)
        if nxt is None:
            return tensordict
        newest = nxt.narrow(self.frame_dim, nxt.shape[self.frame_dim] - 1, 1)
        tensordict = tensordict.exclude(("next", self.key))
        tensordict.set(("next", self.key + "_newest"), newest.contiguous())
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        newest = tensordict.get(("next", self.key + "_newest"), None)
        if newest is None:
            return tensordict
        cur = tensordict.get(self.key)
        stack = torch.cat([cur.narrow(self.frame_dim, 1, cur.shape[self.frame_dim] - 1), newest], dim=self.frame_dim)
        tensordict = tensordict.exclude(("next", self.key + "_newest"))
        tensordict.set(("next", self.key), stack)
        return tensordict


def make_replay_buffer(
    size: int,
    batch_size: int,
    *,
    storage: str = "tensor",
    scratch_dir: str | Path | None = None,
    pixel_key: str | None = None,
    device: str | torch.device = "cpu",
    prefetch: int | None = None,
) -> TensorDictReplayBuffer:
    """A uniform ``TensorDictReplayBuffer``.

    Args:
        storage: ``"tensor"`` (``LazyTensorStorage``, in RAM) or ``"memmap"``
            (``LazyMemmapStorage``, on disk under ``scratch_dir``; the choice for
            Atari's 1M transitions).
        pixel_key: set for frame-stack observations to store them compactly.
    """
    if storage == "memmap":
        store = LazyMemmapStorage(size, scratch_dir=scratch_dir, device=device)
    elif storage == "tensor":
        store = LazyTensorStorage(size, device=device)
    else:
        raise ValueError(f"buffer storage must be 'tensor' or 'memmap', got {storage!r}")
    transform = CompactNextFrames(pixel_key) if pixel_key else None
    return TensorDictReplayBuffer(
        storage=store, sampler=RandomSampler(), batch_size=batch_size, transform=transform, prefetch=prefetch
    )
