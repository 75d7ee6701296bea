"""RecencySampler weights and episode-respecting sequence sampling."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from gats_rl.data import (
    RecencySampler,
    RewardClassSampler,
    gdm_batch_from_sequences,
    sample_reward_classes,
    sample_sequences,
)
from gats_rl.data.replay import make_replay_buffer
from tests.helpers import (
    NA,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------- samplers
def _storage_with(n_written, capacity, done_at=(), traj=None):
    st = LazyTensorStorage(capacity)
    rb = TensorDictReplayBuffer(storage=st, batch_size=4)
    t = torch.arange(n_written)
    done = torch.zeros(n_written, 1, dtype=torch.bool)
    done[list(done_at)] = True
    td = TensorDict({"t": t, "next": {"done": done}}, [n_written])
    if traj is not None:
        td["traj"] = traj
    for chunk in td.split(37):  # several writes, wrapping around
        rb.extend(chunk)
    return rb, st


@pytest.mark.parametrize("kind", ["half_life", "power", "mix"])
def test_recency_sampler_matches_weights(kind):
    rb, st = _storage_with(250, 100)  # wrapped: newest entry (t=249) sits at position 49
    kw = {"half_life": dict(half_life=20.0), "power": dict(power=1.5, scale=5.0),
          "mix": dict(half_life=10.0, uniform_mix=0.3)}[kind]
    sampler = RecencySampler(**kw)
    ages = sampler.ages(st)
    t = st[:]["t"]
    assert torch.equal(ages, 249 - t)  # age = writes since the entry was written
    p = sampler.probabilities(st)
    w = {"half_life": 2.0 ** (-ages.double() / 20), "power": (1 + ages.double() / 5) ** -1.5,
         "mix": 2.0 ** (-ages.double() / 10)}[kind]
    expected = w / w.sum()
    if kind == "mix":
        expected = 0.7 * expected + 0.3 / 100
    assert torch.allclose(p, expected)
    sampler._rng = torch.Generator().manual_seed(0)
    n = 200_000
    idx, _ = sampler.sample(st, n)
    freq = torch.bincount(idx, minlength=100).double() / n
    assert (freq - p).abs().max() < 4 * (p * (1 - p) / n).sqrt().max() + 1e-4
    chi2 = ((freq - p) ** 2 / p.clamp_min(1e-12) * n)[p * n > 5].sum()
    dof = int((p * n > 5).sum()) - 1
    assert chi2 < dof + 5 * (2 * dof) ** 0.5  # ~5 sigma of a chi-square with dof degrees
    # and through a replay buffer
    rb2 = TensorDictReplayBuffer(storage=st, sampler=RecencySampler(half_life=5.0), batch_size=256)
    assert rb2.sample()["t"].float().mean() > 240


def _rewarded_storage(rewards, capacity):
    st = LazyTensorStorage(capacity)
    rb = TensorDictReplayBuffer(storage=st, batch_size=4)
    n = len(rewards)
    td = TensorDict({"t": torch.arange(n), "next": {"done": torch.zeros(n, 1, dtype=torch.bool),
                                                   "reward": torch.tensor(rewards, dtype=torch.float32)[:, None]}}, [n])
    for chunk in td.split(37):
        rb.extend(chunk)
    return rb, st


def test_reward_class_sampler_gives_each_class_its_share_with_recency_inside():
    rewards = torch.zeros(250)
    rewards[[20, 160, 170, 245]] = torch.tensor([-1.0, -3.0, -1.0, -1.0])  # raw rewards: the sign is the class
    rewards[[200, 248]] = torch.tensor([1.0, 0.5])
    rb, st = _rewarded_storage(rewards.tolist(), 100)  # wrapped: positions hold t = 150..249
    shares = (0.25, 0.5, 0.25)
    sampler = RewardClassSampler(shares, half_life=20.0)
    p = sampler.probabilities(st)
    # Brute force: per class, the recency weights renormalised to that class's share.
    ages = (249 - st[:]["t"]).double()
    w = 2.0 ** (-ages / 20)
    cls = torch.sign(st[:]["next", "reward"].reshape(-1)).long() + 1
    present = [c for c in range(3) if (cls == c).any()]
    total = sum(shares[c] for c in present)
    expected = torch.zeros(100, dtype=torch.float64)
    for c in present:
        m = cls == c
        expected[m] = shares[c] / total * w[m] / w[m].sum()
    assert torch.allclose(p, expected)
    sampler._rng = torch.Generator().manual_seed(1)
    n = 100_000
    idx, _ = sampler.sample(st, n)
    drawn = torch.bincount(cls[idx], minlength=3).double() / n
    assert torch.allclose(drawn, torch.tensor([shares[c] / total if c in present else 0.0 for c in range(3)],
                                             dtype=torch.float64), atol=0.01)
    # the log prior ratio a logit-adjusted loss adds: log(drawn share / recency mass) per class
    mass = torch.tensor([float(w[cls == c].sum() / w.sum()) for c in range(3)], dtype=torch.float64)
    ratio = torch.tensor([shares[c] / total for c in range(3)], dtype=torch.float64) / mass
    assert torch.allclose(sampler.log_prior_ratio(st).double(), ratio.log(), atol=1e-5)
    # a class that is absent gives its share to the others; with only zeros it is the recency sampler
    rb0, st0 = _rewarded_storage([0.0] * 50, 100)
    assert torch.allclose(RewardClassSampler(shares, half_life=20.0).probabilities(st0),
                          RecencySampler(half_life=20.0).probabilities(st0))
    # through a replay buffer, rebuilt by sample_reward_classes
    batch = sample_reward_classes(rb, 4000, (0.5, 0.0, 0.5), generator=torch.Generator().manual_seed(2),
                                  adjustment_key="adj")
    assert batch.shape == (4000,) and (batch["next", "reward"] != 0).all()
    adj = RewardClassSampler((0.5, 0.0, 0.5)).log_prior_ratio(st)
    assert adj[1] == 0 and adj[0] > 0 and adj[2] > 0  # the zero class is not drawn: no offset
    assert torch.equal(batch["adj"], adj.expand(4000, 3))


@pytest.mark.parametrize("shares", [(1.0, 2.0), (0.0, 0.0, 0.0), (-1.0, 1.0, 1.0), (float("nan"), 1.0, 1.0)])
def test_reward_class_sampler_rejects_bad_shares(shares):
    with pytest.raises(ValueError, match="3 non-negative numbers"):
        RewardClassSampler(shares)


def test_recency_sampler_not_full_storage_uniform_default():
    rb, st = _storage_with(30, 100)
    s = RecencySampler()
    assert torch.equal(s.ages(st), 29 - torch.arange(30))
    assert torch.allclose(s.probabilities(st), torch.full((30,), 1 / 30, dtype=torch.float64))
    # the cached window mask follows new writes
    seq = RecencySampler(half_life=3.0, seq_len=4)
    assert seq.probabilities(st)[27:].sum() == 0 and seq.probabilities(st)[26] > 0
    rb.extend(TensorDict({"t": torch.arange(30, 40), "next": {"done": torch.zeros(10, 1, dtype=torch.bool)}}, [10]))
    p = seq.probabilities(st)
    assert p.shape == (40,) and p[36] > 0 and p[37:].sum() == 0 and p.argmax() == 36


@pytest.mark.parametrize("use_traj", [False, True])
def test_sequence_sampling_never_crosses_done_or_cursor(use_traj):
    torch.manual_seed(0)
    cap, n, length = 120, 300, 5
    done_at = sorted(torch.randperm(n)[:25].tolist())
    traj = (torch.arange(n) // 17) if use_traj else None  # env blocks without a done between them
    rb, st = _storage_with(n, cap, done_at, traj)
    sampler = RecencySampler(half_life=50.0, seq_len=length, traj_key="traj" if use_traj else None)
    sampler._rng = torch.Generator().manual_seed(1)
    idx, _ = sampler.sample(st, 4000 * length)
    data = st[idx].reshape(-1, length)
    t = data["t"]
    assert (t.diff(dim=1) == 1).all(), "windows are consecutive in time (no wrap over the cursor)"
    assert not data["next", "done"][:, :-1].any(), "no done before a window's last step"
    if use_traj:
        assert (data["traj"] == data["traj"][:, :1]).all()
    # every valid window start has non-zero probability, every invalid one zero
    p = sampler.probabilities(st)
    all_t = st[:]["t"]
    d = torch.zeros(n, dtype=torch.bool)
    d[done_at] = True
    for pos in range(cap):
        t0 = int(all_t[pos])
        ok = t0 + length - 1 < n and not d[t0:t0 + length - 1].any() and t0 >= n - cap
        if use_traj:
            ok = ok and bool((traj[t0:t0 + length] == traj[t0]).all())
        assert (p[pos] > 0) == ok, (pos, t0)
    assert data["next", "done"][:, -1].any(), "a done on the last step is allowed"


def test_sample_sequences_builds_gdm_layout():
    # frame value = time index, so the stacks show whether frames are contiguous
    n, k = 60, 3
    frames = torch.arange(n + 4).clamp(max=255).to(torch.uint8)
    stack = torch.stack([frames[i:i + 4] for i in range(n)])[:, :, None, None].expand(n, 4, 2, 2)
    nxt = torch.stack([frames[i + 1:i + 5] for i in range(n)])[:, :, None, None].expand(n, 4, 2, 2)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[10, 33]] = True
    td = TensorDict({"pixels": stack.contiguous(), "action": torch.arange(n) % NA,
                     "next": {"pixels": nxt.contiguous(), "done": done, "reward": torch.ones(n, 1)}}, [n])
    rb = make_replay_buffer(100, 8, pixel_key="pixels")  # stores ("next", "pixels_newest") only
    rb.extend(td)
    seqs = sample_sequences(rb, 32, k, generator=torch.Generator().manual_seed(0))
    assert seqs.batch_size == (32, k)
    batch = gdm_batch_from_sequences(seqs)
    ps = batch["pixels_seq"][:, :, 0, 0].long()
    assert ps.shape == (32, 4 + k)
    assert (ps.diff(dim=1) == 1).all()
    assert torch.equal(batch["action_seq"], seqs["action"])
    assert batch["reward_seq"].shape == (32, k, 1)
    # straight from the storage (no transform): uses the compact newest frames
    raw = sample_sequences(rb.storage, 8, k, generator=torch.Generator().manual_seed(0))
    assert (gdm_batch_from_sequences(raw)["pixels_seq"][:, :, 0, 0].long().diff(dim=1) == 1).all()
