"""QPrimeLearner: Q' moves towards the DQN's values on generated frames; the DQN does not move."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical

from gats_rl.models import GDMGenerator, make_nature_q_network
from gats_rl.value import QPrimeLearner

pytestmark = pytest.mark.usefixtures("one_thread")


def test_q_prime_closes_its_gap_to_q_on_generated_frames():
    torch.manual_seed(0)
    spec = Categorical(3)
    q, q_prime = make_nature_q_network(spec), make_nature_q_network(spec)
    gen = GDMGenerator(3, channels=(8, 8, 16, 16, 32, 32, 32), noise_dim=0).eval()
    learner = QPrimeLearner(q_prime, q, gen, lr=1e-3)
    assert all(torch.equal(a, b) for a, b in zip(q_prime.parameters(), q.parameters()))  # starts from Q
    frames = torch.randint(0, 255, (8, 5, 84, 84), dtype=torch.uint8)
    batch = TensorDict({"pixels": frames[:, :4], "action": torch.randint(3, (8,)), ("next", "pixels"): frames[:, 1:]},
                       [8])
    q_before = [p.detach().clone() for p in q.parameters()]
    gaps = [learner.update(batch) for _ in range(150)]
    assert gaps[0] > 0  # the generated stack is not the real one, so Q(x^) != Q(x) at first
    assert sum(gaps[-10:]) / 10 < 0.3 * gaps[0], (gaps[0], gaps[-10:])
    assert all(torch.equal(a, b) for a, b in zip(q_before, q.parameters()))  # only Q' learns
    state = learner.state_dict()
    other = QPrimeLearner(make_nature_q_network(spec), q, gen)
    other.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(other.network.parameters(), q_prime.parameters()))
