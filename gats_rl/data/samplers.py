"""Replay samplers for training the GDM and RP: recency-weighted transitions and
episode-respecting sequences.

The paper trains the GDM/RP on "prioritized weighted mini-batches (more weight on
recent samples)" of sequences ``f1..f(4+k)`` with their actions. TorchRL offers uniform
(``RandomSampler``), TD-error (``PrioritizedSampler``, whose C++ extension does not
load beside torch 2.13 here), policy-version staleness (``StalenessAwareSampler``, which
needs a version stamp per entry) and trajectory slices (``SliceSampler``, which picks a
trajectory uniformly, then a start, and knows nothing of recency); none weighs entries by
write age, so :class:`RecencySampler` does, and optionally returns whole windows.

Assumption (sequences): consecutive storage positions hold consecutive time steps of
one environment, i.e. the buffer is extended with a single env's transitions in time
order (or with several envs' data laid out env-major, in which case pass ``traj_key``,
e.g. TorchRL collectors' ``("collector", "traj_ids")``, so windows cannot straddle two
envs' blocks). Storages must be 1-d (``ndim == 1``) and filled by TorchRL's round-robin
writer, whose last write position the storage records; it is what ages are measured from.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["RecencySampler", "RewardClassSampler", "sample_sequences", "sample_reward_classes",
           "gdm_batch_from_sequences"]


class RecencySampler(Sampler):
    """Samples storage entries (or windows of ``seq_len`` consecutive entries) with
    probability decreasing with their age.

    ``age`` counts writes since an entry was written: the newest entry has age 0, the
    one before it 1, and so on, across the wraparound of a full circular storage (the
    oldest entry of a full buffer sits right after the write cursor). A window's age is
    the age of its newest entry. Unnormalised weight of age ``a``:

    * ``half_life=h``: ``w(a) = 2 ** (-a / h)`` (halves every ``h`` writes);
    * ``power=p``: ``w(a) = (1 + a / scale) ** (-p)`` (heavier tail);
    * neither: ``w(a) = 1`` (uniform, like ``RandomSampler``, but window-aware).

    The probabilities are ``(1 - uniform_mix) * w / sum(w) + uniform_mix / n_valid`` over
    the valid entries/windows, so ``uniform_mix > 0`` keeps old data in play.

    With ``seq_len = L > 1`` only windows of ``L`` consecutive time steps are drawn: a
    window starting at ``s`` is valid when it does not run past the newest entry
    (``age(s) >= L - 1``), no entry among its first ``L - 1`` has ``end_key`` set (a done
    on the last step is fine: its ``"next"`` observation is still that episode's), and,
    if ``traj_key`` is given, all its entries share that id. ``sample(storage,
    batch_size)`` then returns ``batch_size // L`` windows as flat indices ``[batch_size]``,
    window-major (as ``SliceSampler`` does): reshape the sample to ``[-1, L]``.

    Reads ``end_key`` (default ``("next", "done")``) and ``traj_key`` from the storage;
    writes nothing. The valid-window mask is cached until the storage changes.
    """

    def __init__(
        self,
        half_life: float | None = None,
        *,
        power: float | None = None,
        scale: float = 1.0,
        uniform_mix: float = 0.0,
        seq_len: int = 1,
        end_key: NestedKey = ("next", "done"),
        traj_key: NestedKey | None = None,
    ):
        if half_life is not None and power is not None:
            raise ValueError("half_life and power are exclusive")
        if half_life is not None and not half_life > 0:
            raise ValueError(f"half_life must be > 0, got {half_life}")
        if not 0.0 <= uniform_mix <= 1.0:
            raise ValueError(f"uniform_mix must be in [0, 1], got {uniform_mix}")
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        self.half_life = half_life
        self.power = power
        self.scale = scale
        self.uniform_mix = uniform_mix
        self.seq_len = seq_len
        self.end_key = end_key
        self.traj_key = traj_key
        self._cache_key = None
        self._cache_mask = None

    def __repr__(self):
        return (f"{type(self).__name__}(half_life={self.half_life}, power={self.power}, "
                f"uniform_mix={self.uniform_mix}, seq_len={self.seq_len})")

    # ----------------------------------------------------------------- weights
    def age_weight(self, age: torch.Tensor) -> torch.Tensor:
        """Unnormalised weight of entries of the given age (see the class docstring)."""
        age = age.double()
        if self.half_life is not None:
            return torch.exp2(-age / self.half_life)
        if self.power is not None:
            return (1.0 + age / self.scale).pow(-self.power)
        return torch.ones_like(age)

    @staticmethod
    def ages(storage: Storage) -> torch.Tensor:
        """``[len(storage)]`` age of each storage position (0 = newest)."""
        n = len(storage)
        if getattr(storage, "ndim", 1) != 1:
            raise NotImplementedError("RecencySampler needs a 1-d storage (ndim == 1)")
        last = getattr(storage, "_last_cursor_index", None)
        if last is None:
            last = n - 1  # written but never through set(): assume in-order from 0
        return torch.remainder(int(last) - torch.arange(n), n)

    def _valid_starts(self, storage: Storage, ages: torch.Tensor) -> torch.Tensor:
        n, length = len(storage), self.seq_len
        key = (getattr(storage, "_mutation_revision", None), n, getattr(storage, "_last_cursor_index", None))
        if key[0] is not None and key == self._cache_key:
            return self._cache_mask
        valid = ages >= length - 1
        if length > 1:
            # Slicing a TensorStorage/LazyMemmapStorage gives views: only the done and
            # trajectory columns are read (measured on a 50k-transition memmap buffer:
            # RSS unchanged by ``storage[:]``, +0.6 MB once the done column is read).
            data = storage[:]
            done = data.get(self.end_key).reshape(n).bool()
            # Dones among the first L-1 entries of each (circular) window, by cumsum.
            ext = torch.cat([done, done[: length - 1]]).long()
            csum = torch.cat([ext.new_zeros(1), ext.cumsum(0)])
            inner_dones = csum[torch.arange(n) + length - 1] - csum[:n]
            valid &= inner_dones == 0
            if self.traj_key is not None:
                traj = data.get(self.traj_key).reshape(n)
                idx = (torch.arange(n)[:, None] + torch.arange(length)) % n
                valid &= (traj[idx] == traj[:, None]).all(1)
        self._cache_key, self._cache_mask = key, valid
        return valid

    def probabilities(self, storage: Storage) -> torch.Tensor:
        """``[len(storage)]`` probability that one draw picks each position (as an
        entry, or as the start of a window); zeros on invalid windows."""
        n = len(storage)
        if n == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        ages = self.ages(storage)
        valid = self._valid_starts(storage, ages)
        n_valid = int(valid.sum())
        if n_valid == 0:
            raise RuntimeError(f"no window of {self.seq_len} consecutive steps without a done in the storage")
        w = self.age_weight(ages - (self.seq_len - 1)) * valid
        p = w / w.sum()
        if self.uniform_mix:
            p = (1.0 - self.uniform_mix) * p + self.uniform_mix * valid.double() / n_valid
        return p

    # ----------------------------------------------------------------- Sampler API
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if batch_size % self.seq_len:
            raise ValueError(f"batch_size {batch_size} is not a multiple of seq_len {self.seq_len}")
        p = self.probabilities(storage)
        num = batch_size // self.seq_len
        starts = torch.multinomial(p.float(), num, replacement=True, generator=self._rng)
        if self.seq_len == 1:
            return starts, {}
        index = (starts[:, None] + torch.arange(self.seq_len)) % len(storage)
        return index.reshape(-1), {}

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        if len(storage) == 0:
            return 0
        return int(self._valid_starts(storage, self.ages(storage)).sum())

    def _empty(self):
        self._cache_key = self._cache_mask = None

    def dumps(self, path):
        ...  # stateless: the weights are recomputed from the storage

    def loads(self, path):
        ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return


class RewardClassSampler(RecencySampler):
    """Samples single transitions so that each clipped-reward class (-1, 0, +1) gets a
    set share of the draws; within a class, entries keep their recency weights.

    Why: the reward predictor sees a Pong point in about 1 transition of 120, so a
    mini-batch of the world model's windows holds about one event, and a plain or
    class-weighted cross-entropy stays at "always 0" for thousands of updates
    (docs/gdm.md). Oversampling the rare classes is the usual fix for such imbalance;
    TorchRL's samplers weigh by TD error or age, not by a label, hence this one.

    ``shares`` = ``(s_neg, s_zero, s_pos)``, non-negative, not all zero: the probability
    that a draw comes from each class. A class absent from the storage gives its share to
    the others in proportion, so before the first reward this is the recency sampler.
    The other arguments are :class:`RecencySampler`'s (``seq_len`` is 1).

    Reads ``reward_key`` (default ``("next", "reward")``; its sign is the class) from
    the storage; writes nothing.
    """

    def __init__(self, shares, half_life: float | None = None, *, reward_key: NestedKey = ("next", "reward"),
                 **kwargs):
        shares = torch.as_tensor(shares, dtype=torch.float64).reshape(-1)
        if shares.numel() != 3 or not torch.isfinite(shares).all() or (shares < 0).any() or shares.sum() <= 0:
            raise ValueError(f"reward class shares must be 3 non-negative numbers (for -1, 0, +1), not all 0; "
                             f"got {shares.tolist()}")
        super().__init__(half_life, seq_len=1, **kwargs)
        self.shares = shares / shares.sum()
        self.reward_key = reward_key

    def __repr__(self):
        return f"{super().__repr__()[:-1]}, shares={self.shares.tolist()})"

    def class_masses(self, storage: Storage) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(p_recency [n], class [n], recency mass of each class [3], share drawn from each class [3])``."""
        p = super().probabilities(storage)
        reward = storage[:].get(self.reward_key).reshape(len(storage))
        cls = (torch.sign(reward).long() + 1)
        mass = torch.zeros(3, dtype=p.dtype).index_add_(0, cls, p)
        target = self.shares * (mass > 0)
        # Only classes with a zero share are present: draw as recency.
        target = mass.clone() if target.sum() == 0 else target / target.sum()
        return p, cls, mass, target

    def probabilities(self, storage: Storage) -> torch.Tensor:
        p, cls, mass, target = self.class_masses(storage)
        scale = torch.where(mass > 0, target / mass.clamp_min(torch.finfo(p.dtype).tiny), 0.0)
        return p * scale[cls]

    def log_prior_ratio(self, storage: Storage) -> torch.Tensor:
        """``[3]`` ``log(drawn share / recency mass)`` per class (0 for a class not drawn):
        what resampling adds to the log-odds of each class, so a classifier trained on
        ``logits + this`` learns the posterior of the recency distribution (logit
        adjustment, Menon et al. 2021)."""
        _, _, mass, target = self.class_masses(storage)
        drawn = (mass > 0) & (target > 0)
        return torch.where(drawn, target.clamp_min(1e-300).log() - mass.clamp_min(1e-300).log(), 0.0).float()


def sample_reward_classes(
    source: ReplayBuffer | Storage,
    batch_size: int,
    shares,
    *,
    reward_key: NestedKey = ("next", "reward"),
    half_life: float | None = None,
    power: float | None = None,
    uniform_mix: float = 0.0,
    generator: torch.Generator | None = None,
    adjustment_key: NestedKey | None = None,
) -> TensorDictBase:
    """``batch_size`` single transitions ``[batch_size]`` drawn by :class:`RewardClassSampler`
    (class shares, recency weights within a class); ``source`` as in :func:`sample_sequences`.
    With ``adjustment_key`` set, also writes there the sampler's ``[3]``
    :meth:`~RewardClassSampler.log_prior_ratio`, expanded to ``[batch_size, 3]``."""
    storage = source.storage if isinstance(source, ReplayBuffer) else source
    sampler = RewardClassSampler(shares, half_life, power=power, uniform_mix=uniform_mix, reward_key=reward_key)
    sampler._rng = generator
    index, _ = sampler.sample(storage, batch_size)
    batch = source[index]
    if adjustment_key is not None:
        batch.set(adjustment_key, sampler.log_prior_ratio(storage).expand(batch_size, 3).clone())
    return batch


def sample_sequences(
    source: ReplayBuffer | Storage,
    batch_size: int,
    length: int,
    *,
    end_key: NestedKey = ("next", "done"),
    traj_key: NestedKey | None = None,
    half_life: float | None = None,
    power: float | None = None,
    uniform_mix: float = 0.0,
    generator: torch.Generator | None = None,
) -> TensorDictBase:
    """``batch_size`` windows of ``length`` consecutive transitions, as a ``[batch_size,
    length]`` tensordict, none crossing an episode end (see :class:`RecencySampler` for
    the validity rule and the recency weights; defaults: uniform).

    ``source`` is a replay buffer (its transforms apply, e.g. ``CompactNextFrames``
    rebuilds ``("next", "pixels")``) or a bare storage.
    """
    storage = source.storage if isinstance(source, ReplayBuffer) else source
    sampler = RecencySampler(half_life, power=power, uniform_mix=uniform_mix, seq_len=length,
                             end_key=end_key, traj_key=traj_key)
    sampler._rng = generator
    index, _ = sampler.sample(storage, batch_size * length)
    data = source[index]
    return data.reshape(batch_size, length)


def gdm_batch_from_sequences(
    sequences: TensorDictBase,
    *,
    pixel_key: NestedKey = "pixels",
    action_key: NestedKey = "action",
    next_pixel_key: NestedKey = ("next", "pixels"),
    reward_key: NestedKey | None = ("next", "reward"),
    history: int = 0,
    out_pixels_key: NestedKey = "pixels_seq",
    out_actions_key: NestedKey = "action_seq",
    out_reward_key: NestedKey = "reward_seq",
) -> TensorDict:
    """Turns ``[B, L]`` consecutive transitions into the :class:`~gats_rl.objectives.GDMLoss` layout.

    Reads ``pixel_key`` (``[B, L, 4, H, W]`` stacks), ``next_pixel_key`` (next stacks,
    or ``next_pixel_key + "_newest"`` single frames as ``CompactNextFrames`` stores them),
    ``action_key`` and optionally ``reward_key``. Writes ``out_pixels_key``:
    ``[B, 4 + L - history, H, W]`` (the stack of step ``history`` followed by the newest
    next frame of each later step), ``out_actions_key``: ``[B, L]`` (or ``[B, L, A]``)
    and ``out_reward_key``: ``[B, L - history, ...]``.

    ``history`` = ``action_seq_len - 1`` for a generator conditioned on ``L > 1``
    actions: the first ``history`` transitions then only contribute their actions.
    """
    if sequences.ndim != 2:
        raise ValueError(f"expected a [B, L] tensordict, got batch size {sequences.batch_size}")
    b, length = sequences.batch_size
    stack = sequences.get(pixel_key)[:, history]
    nxt = sequences.get(next_pixel_key, None)
    if nxt is not None:
        newest = nxt[:, history:, -1]
    else:
        key = next_pixel_key[:-1] + (next_pixel_key[-1] + "_newest",) if isinstance(next_pixel_key, tuple) \
            else next_pixel_key + "_newest"
        newest = sequences.get(key)[:, history:, -1]
    out = TensorDict(
        {out_pixels_key: torch.cat([stack, newest], 1), out_actions_key: sequences.get(action_key)},
        batch_size=[b],
    )
    if reward_key is not None and reward_key in sequences.keys(True):
        out.set(out_reward_key, sequences.get(reward_key)[:, history:])
    return out

