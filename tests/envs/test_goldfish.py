import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gats_rl.envs import ACTION_NAMES, GoldfishEnv, GoldfishLayout

UP, DOWN, LEFT, RIGHT = (ACTION_NAMES.index(a) for a in ("up", "down", "left", "right"))


def step_from(env, position, action, step_count=0):
    """One env step from a given position (the env keeps no hidden state)."""
    td = env.reset()
    td["position"] = torch.tensor([position])
    td["step_count"] = torch.tensor([[step_count]])
    td["action"] = torch.tensor([action])
    return env.step(td)["next"]


@pytest.mark.parametrize("batch", [(), (5,)])
@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_check_env_specs(batch, encoding):
    check_env_specs(GoldfishEnv(batch_size=batch, action_encoding=encoding))


def test_default_layout_is_the_notebooks():
    lay = GoldfishLayout()
    assert (lay.width, lay.height, lay.start, lay.bucket) == (10, 10, (0, 0), (9, 0))
    assert set(lay.shark_cells) == {(x, 9) for x in range(10)}
    assert lay.step_cost == 0.05 and lay.max_steps == 100 and lay.gamma == 0.99


def test_walls_keep_the_fish_in_place():
    env = GoldfishEnv(batch_size=[1])
    for action in (UP, LEFT):
        nxt = step_from(env, (0, 0), action)
        assert nxt["position"].tolist() == [[0, 0]]
        assert nxt["reward"].item() == pytest.approx(-0.05)
        assert not nxt["done"].item()
    nxt = step_from(env, (9, 5), RIGHT)
    assert nxt["position"].tolist() == [[9, 5]]


def test_shark_ends_with_minus_one():
    env = GoldfishEnv(batch_size=[1])
    nxt = step_from(env, (3, 8), DOWN)
    assert nxt["position"].tolist() == [[3, 9]]
    assert nxt["reward"].item() == -1.0
    assert nxt["terminated"].item() and nxt["done"].item() and not nxt["truncated"].item()


def test_bucket_ends_with_plus_one():
    env = GoldfishEnv(batch_size=[1])
    nxt = step_from(env, (8, 0), RIGHT)
    assert nxt["position"].tolist() == [[9, 0]]
    assert nxt["reward"].item() == 1.0
    assert nxt["terminated"].item()
    # From below the bucket, moving up also reaches it.
    assert step_from(env, (9, 1), UP)["reward"].item() == 1.0


def test_ordinary_move_costs_the_step_cost():
    env = GoldfishEnv(batch_size=[1])
    nxt = step_from(env, (4, 4), DOWN)
    assert nxt["position"].tolist() == [[4, 5]]
    assert nxt["reward"].item() == pytest.approx(-0.05)
    assert nxt["observation"][0].tolist() == pytest.approx([4 / 9, 5 / 9])


def test_truncation_after_max_steps():
    env = GoldfishEnv(batch_size=[1])
    td = env.reset()
    for t in range(100):
        td["action"] = torch.tensor([UP])  # bumps into the top wall forever
        out = env.step(td)
        nxt = out["next"]
        if t < 99:
            assert not nxt["done"].item()
        td = env.step_mdp(out)
    assert nxt["truncated"].item() and nxt["done"].item() and not nxt["terminated"].item()
    assert nxt["step_count"].item() == 100


def test_batched_rollout_resets_only_finished_fish():
    env = GoldfishEnv(GoldfishLayout(width=3, height=3, bucket=(2, 0)), batch_size=[2])
    td = env.reset()
    actions = [[RIGHT, DOWN], [RIGHT, UP]]  # fish 0 reaches the bucket in 2 steps; fish 1 hits a shark at once
    for a in actions:
        td["action"] = torch.tensor(a)
        out, td = env.step_and_maybe_reset(td)
    assert out["next", "reward"].squeeze(-1).tolist() == [1.0, pytest.approx(-0.05)]
    assert td["position"].tolist() == [[0, 0], [0, 0]]  # fish 0 was reset, fish 1 reset after the shark


def test_transition_is_pure_and_matches_step():
    env = GoldfishEnv(batch_size=[64])
    g = torch.Generator().manual_seed(0)
    pos = torch.stack([torch.randint(0, 10, (64,), generator=g), torch.randint(0, 9, (64,), generator=g)], -1)
    act = torch.randint(0, 4, (64,), generator=g)
    nxt, rew, term = env.transition(pos, act)
    nxt2, rew2, term2 = env.transition(pos, act)
    assert torch.equal(nxt, nxt2) and torch.equal(rew, rew2) and torch.equal(term, term2)
    td = env.reset()
    td["position"], td["action"] = pos, act
    out = env.step(td)["next"]
    assert torch.equal(out["position"], nxt)
    assert torch.equal(out["reward"].squeeze(-1), rew)
    assert torch.equal(out["terminated"].squeeze(-1), term)
    # Any leading batch shape.
    n3, r3, t3 = env.transition(pos.view(4, 16, 2), act.view(4, 16))
    assert torch.equal(n3.view(64, 2), nxt) and r3.shape == (4, 16)


def test_render_draws_the_layout():
    lay = GoldfishLayout()
    img = GoldfishEnv(lay, batch_size=[1]).render(cell_px=10)
    assert img.shape == (100, 100, 3) and img.dtype.name == "uint8"
    shark_px, bucket_px = img[95, 55], img[5, 95]
    assert tuple(shark_px) == (200, 40, 40) and tuple(bucket_px) == (240, 200, 30)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(bucket=(10, 0)), "outside the 10x10 grid"),
        (dict(start=(0, 9)), "must not be a terminal"),
        (dict(sharks=((9, 0),)), "cannot also be a shark"),
        (dict(max_steps=0), "max_steps"),
    ],
)
def test_bad_layouts_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GoldfishLayout(**kwargs)


def test_q_star_matches_hand_computed_values_on_3x3():
    # 3x3, start (0,0), bucket (2,0), sharks on row y=2, step cost 0.05, gamma 0.9.
    layout = GoldfishLayout(width=3, height=3, start=(0, 0), bucket=(2, 0), gamma=0.9)
    q = layout.q_star()
    g, c = 0.9, 0.05
    v10 = 1.0                      # from (1,0), "right" reaches the bucket: +1, terminal
    v00 = -c + g * v10             # (0,0): right to (1,0), then right
    v11 = -c + g * v10             # (1,1): up to (1,0)
    torch.testing.assert_close(q[1, 0, 3], torch.tensor(1.0))
    torch.testing.assert_close(q[0, 0, 3], torch.tensor(v00))
    v01 = -c + g * max(v11, v00)   # (0,1): right to (1,1) or up to (0,0)
    torch.testing.assert_close(q[0, 0, 1], torch.tensor(-c + g * v01))  # down to (0,1)
    torch.testing.assert_close(q[0, 1, 1], torch.tensor(-1.0))  # (0,1) down: shark
    torch.testing.assert_close(q[0, 0, 0], torch.tensor(-c + g * v00))  # up: wall, stays at (0,0)
    torch.testing.assert_close(q[2, 1, 0], torch.tensor(1.0))  # (2,1) up: bucket


@pytest.mark.parametrize("batch", [(), (3,)])
def test_raw_observation_is_the_integer_position_and_passes_the_specs(batch):
    env = GoldfishEnv(batch_size=batch, observation="raw")
    check_env_specs(env)
    td = env.rollout(30)
    assert torch.equal(td["next", "observation"], td["next", "position"].float())
    assert float(env.observation_spec["observation"].space.high.max()) == 9.0
    unit = GoldfishEnv(observation="unit")
    torch.testing.assert_close(unit.observation_from_position(torch.tensor([9, 3])), torch.tensor([1.0, 3 / 9]))
    with pytest.raises(ValueError, match=r"observation must be one of \('unit', 'raw'\), got 'scaled'"):
        GoldfishEnv(observation="scaled")


def test_departure_timing_pays_the_cell_left_with_the_life_cost_and_ends_one_step_later():
    layout = GoldfishLayout(reward_on="departure")
    env = GoldfishEnv(layout)
    # moving into the bucket is an ordinary step; acting from it pays 1 - 0.05 and ends
    nxt = step_from(env, (8, 0), RIGHT)
    assert nxt["position"].tolist() == [[9, 0]] and not nxt["terminated"].item()
    assert nxt["reward"].item() == pytest.approx(-0.05)
    nxt = step_from(env, (9, 0), LEFT)
    assert nxt["terminated"].item() and nxt["reward"].item() == pytest.approx(0.95)
    nxt = step_from(env, (3, 9), UP)
    assert nxt["terminated"].item() and nxt["reward"].item() == pytest.approx(-1.05)
    # the notebook's numbers: best 0.5, diving straight down -1.5, and the bucket cell is a live state
    assert layout.best_and_worst_return()[0] == pytest.approx(0.5)
    assert GoldfishLayout().best_and_worst_return()[0] == pytest.approx(0.6)
    assert layout.live_cells().shape[0] == 100 and GoldfishLayout().live_cells().shape[0] == 89
    with pytest.raises(ValueError, match=r"reward_on must be one of \('arrival', 'departure'\), got 'later'"):
        GoldfishLayout(reward_on="later")


@pytest.mark.parametrize("reward_on", ["arrival", "departure"])
def test_best_and_worst_return_match_every_action_sequence(reward_on):
    import itertools

    layout = GoldfishLayout(width=3, height=2, start=(0, 0), bucket=(2, 0), sharks=((1, 1),), max_steps=5,
                            reward_on=reward_on)
    returns = []
    for seq in itertools.product(range(4), repeat=layout.max_steps):
        pos, total = torch.tensor(layout.start), 0.0
        for a in seq:
            pos, r, t = layout.transition(pos, torch.tensor(a))
            total += float(r)
            if t:
                break
        returns.append(total)
    best, worst = layout.best_and_worst_return()
    assert best == pytest.approx(max(returns)) and worst == pytest.approx(min(returns))
