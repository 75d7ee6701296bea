"""Data: replay buffers with compact frame storage (:mod:`replay`), recency-weighted and
sequence sampling (:mod:`samplers`), Atari frames collected to disk for the world
model (:mod:`frames`). (The Goldfish study's per-member memories are :mod:`gats_rl.study.replay`.)"""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.data.frames import collect_frames, load_frame_buffer
from gats_rl.data.replay import CompactNextFrames, make_replay_buffer
from gats_rl.data.samplers import (
    RecencySampler,
    RewardClassSampler,
    gdm_batch_from_sequences,
    sample_reward_classes,
    sample_sequences,
)

__all__ = [
    "CompactNextFrames",
    "RecencySampler",
    "RewardClassSampler",
    "collect_frames",
    "gdm_batch_from_sequences",
    "load_frame_buffer",
    "make_replay_buffer",
    "sample_reward_classes",
    "sample_sequences",
]
