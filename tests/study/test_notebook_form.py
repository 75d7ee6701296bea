"""The study's notebook form (``goldfish_study_notebook``) is the authors' notebook: a
plain transcription of the notebook's training loop and ``recurs`` (kazizzad/GATS,
``synthetic/Grid.ipynb``, read in ``../shared/notes/goldfish-notebook.md``), run on the
same random streams as the study's table engine, gives the same actions and weights."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from gats_rl.config import load_config
from gats_rl.study import engines
from gats_rl.study.agents import parse_agents
from gats_rl.study.replay import NotebookReplay

W, H = 10, 10
W_, H_, H__ = W - 1, 0, H - 1  # the bucket (w_, h_) and the shark row h__, as the notebook names them
GAMMA, POS_REW, LIFE_COST = 0.99, 1, 0.05
BATCH, EPSILON, TARGET_UPDATE = 64, 0.1, 10000


class DQN(nn.Module):
    """The notebook's network: fc1 Linear(2, 50), ReLU, fc3 Linear(50, 4)."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(2, 50)
        self.fc3 = nn.Linear(50, 4)

    def forward(self, x):
        return self.fc3(torch.relu(self.fc1(x.view(x.size(0), -1))))


# The notebook builds these two tensors inside every comparison; built once here (speed).
_BUCKET = torch.tensor([[W_, H_]], dtype=torch.int8)
_SHARK_ROW = torch.tensor([H__], dtype=torch.int8)


def _at_bucket(s):
    return torch.all(torch.eq(s, _BUCKET)).type(torch.FloatTensor)


def _at_shark(s):
    return torch.all(torch.eq(s[1], _SHARK_ROW)).type(torch.FloatTensor)


def recurs(imagine_, h, Q, dtype, cache):
    """The notebook's planner, line for line: the y-clamp uses the remaining depth ``h``,
    the reward is the imagined state's after the move, no stop at terminals, strict ``>``.
    For a fixed Q it is a pure function of (state, h): ``cache`` keeps its results until Q
    changes (speed only)."""
    key = (int(imagine_[0]), int(imagine_[1]), h)
    if key in cache:
        return cache[key]
    cache[key] = out = _recurs(imagine_, h, Q, dtype, cache)
    return out


def _recurs(imagine_, h, Q, dtype, cache):
    if h == 0:
        val = Q(imagine_.unsqueeze(0).unsqueeze(0).type(dtype)).max(1)
        return val[0], val[1][0]
    action = 0
    for i in range(4):
        imagine = torch.clone(imagine_)
        if i == 0:
            imagine[1] = torch.clamp(imagine_[1] - 1, 0, h - 1)
        if i == 1:
            imagine[0] = torch.clamp(imagine_[0] - 1, 0, W - 1)
        if i == 2:
            imagine[1] = torch.clamp(imagine_[1] + 1, 0, h - 1)
        if i == 3:
            imagine[0] = torch.clamp(imagine_[0] + 1, 0, W - 1)
        cum_return = GAMMA * recurs(imagine, h - 1, Q, dtype, cache)[0] + POS_REW * _at_bucket(imagine) - _at_shark(imagine) - LIFE_COST
        if i == 0:
            cum_return_ = cum_return
        elif cum_return > cum_return_:
            cum_return_ = torch.clone(cum_return)
            action = i
    return cum_return_, torch.tensor(action)


def notebook_run(lookahead: int, tot_time: int, seed: int, gen: torch.Generator, dtype=torch.float32):
    """The notebook's loop for one run, stopped after ``tot_time`` steps. Its three random
    sources read ``gen`` in the study's order: ``random.random()`` is ``torch.rand(1)``,
    ``random.randrange(4)`` is ``torch.randint(4, (1,))`` (drawn every step, used when
    exploring), ``np.random.choice(time, 64)`` is ``floor(torch.rand(1, 64) * time)``.
    ``dtype`` is the notebook's own ``dtype`` variable (its networks and inputs; the rewards
    stay float32, as its ``.type(torch.FloatTensor)`` makes them). Its growing
    ``torch.cat`` arrays are preallocated here (the same rows, in the same order)."""
    torch.manual_seed(seed)
    Q = DQN().type(dtype)
    Target_Q = DQN().type(dtype)
    optimizer = torch.optim.SGD(Q.parameters(), lr=0.0001, momentum=0.9)
    states = torch.zeros((2 * tot_time + 1, 2), dtype=torch.int8)  # row 0: the start (0, 0)
    num_states = 1
    actions = torch.zeros(tot_time, dtype=torch.long)
    rewards = torch.zeros(tot_time, dtype=torch.float32)
    time = 0
    cache = {}  # recurs's results for the current Q
    while time < tot_time:
        t, goal = 0, 0
        if time > 0:
            states[num_states] = torch.tensor([0, 0], dtype=torch.int8)
            num_states += 1
        state = torch.clone(states[num_states - 1])
        while t < 100 and goal == 0 and time < tot_time:
            time = time + 1
            next_state = torch.clone(state)
            sample = torch.rand(1, generator=gen)
            random_action = torch.randint(4, (1,), generator=gen)[0]
            if sample < EPSILON:
                action = random_action
            else:
                action = recurs(state, lookahead, Q, dtype, cache)[1]
            actions[time - 1] = action
            reward = POS_REW * _at_bucket(state) - _at_shark(state) - LIFE_COST
            if reward != -1 * LIFE_COST:
                goal = 1
            rewards[time - 1] = reward
            if action == 0:
                next_state[1] = torch.clamp(state[1] - 1, 0, H - 1)
            if action == 1:
                next_state[0] = torch.clamp(state[0] - 1, 0, W - 1)
            if action == 2:
                next_state[1] = torch.clamp(state[1] + 1, 0, H - 1)
            if action == 3:
                next_state[0] = torch.clamp(state[0] + 1, 0, W - 1)
            states[num_states] = next_state
            num_states += 1
            state = torch.clone(next_state)
            if time > 5000 and time % 4 == 0:
                choices = (torch.rand(1, BATCH, generator=gen)[0] * time).long()
                current_action = actions[choices]
                # (The notebook's test of the life cost reads its float32 rewards: with dtype
                # float32, as there, this is `current_rewards == -1 * life_cost`.)
                bootstrap = (rewards[choices] == -1 * LIFE_COST).type(dtype)
                current_rewards = rewards[choices].type(dtype)
                current_nextstates = states[choices + 1].type(dtype)
                current_value = Q(states[choices].type(dtype))[torch.arange(BATCH), current_action]
                loss = (current_value - current_rewards
                        - bootstrap * GAMMA
                        * Target_Q(current_nextstates).max(1)[0].detach())
                d_error = loss.clamp(-1, 1)
                optimizer.zero_grad()
                current_value.backward(d_error.data)
                optimizer.step()
                cache.clear()
            t = t + 1
            if time % TARGET_UPDATE == 0:
                Target_Q.load_state_dict(Q.state_dict())
    return actions.tolist(), Q


def _study_run(depth: int, steps: int, seed: int, monkeypatch, dtype: str):
    cfg = load_config("goldfish_study_notebook",
                      overrides=[f"study.steps={steps}", "study.eval_every=0", f"study.dtype={dtype}"])
    replays = []
    original = NotebookReplay.__init__

    def keep(self, *args, **kwargs):
        original(self, *args, **kwargs)
        replays.append(self)

    monkeypatch.setattr(NotebookReplay, "__init__", keep)
    agent = "dqn" if depth == 0 else f"gats-{depth}"
    result = engines.run_agents(parse_agents([agent]), cfg, [seed], progress=False)[0]
    (replay,) = replays
    actions = (replay.flat[0, :steps].long() % 4).tolist()
    return actions, result["params"][0]


def _check_same_run(depth, steps, seed, dtype, monkeypatch, weights_atol):
    actions, params = _study_run(depth, steps, seed, monkeypatch, dtype)
    # The study's random stream: engines._Setup seeds its generator with seeds[0] + 17.
    nb_actions, Q = notebook_run(depth, steps, seed, torch.Generator().manual_seed(seed + 17),
                                 getattr(torch, dtype))
    assert len(nb_actions) == len(actions) == steps
    first_diff = next((i for i, (a, b) in enumerate(zip(actions, nb_actions)) if a != b), None)
    assert first_diff is None, f"first different action at step {first_diff + 1}"
    ours = [params["0", "weight"], params["0", "bias"], params["2", "weight"], params["2", "bias"]]
    theirs = [Q.fc1.weight, Q.fc1.bias, Q.fc3.weight, Q.fc3.bias]
    for a, b in zip(ours, theirs):
        assert a.dtype == b.dtype == getattr(torch, dtype)
        assert torch.allclose(a, b.detach(), atol=weights_atol, rtol=0), (a - b).abs().max()
    # The run learned: the weights moved well away from their initial values.
    torch.manual_seed(seed)
    assert (DQN().type(Q.fc3.weight.dtype).fc3.weight - Q.fc3.weight).abs().max() > 1e-2


@pytest.mark.parametrize("depth", [0, 1, 2])
def test_the_notebook_form_is_the_notebook_in_float64_actions_and_weights(depth, monkeypatch):
    """float64 (``study.dtype``) on both sides, so that the comparison is of the logic: in
    float32 the ensemble's batched matmul sums a weight gradient over the batch in another
    order than ``nn.Linear`` (1 ulp), and a hidden unit that switches on inside that
    rounding moves the weights by one update's worth (measured: 1.6e-7 at 17k steps, 2.6e-5
    at 20k, same actions)."""
    _check_same_run(depth, 20_000, 3, "float64", monkeypatch, 1e-6)


@pytest.mark.slow  # (~40 s; the float64 runs above check the transcription at depths 0, 1 and 2)
def test_the_notebook_form_takes_the_notebooks_actions_in_float32(monkeypatch):
    """The study's own dtype: the same actions for 20k steps at depth 2, the weights as close
    as float32 rounding lets them be."""
    _check_same_run(2, 20_000, 3, "float32", monkeypatch, 1e-3)
