"""AtariTrueModelEnv against the real game: from the states a real AtariEnv writes, every
step gives what the real env gave (frames, reward, game over, the next state's bytes),
every node of a planner's tree is what replaying its actions on a fresh real env gives,
and the planner's Xi on it is the brute-force one. Bad input raises, naming the value."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.modules import QValueActor

from gats_rl.envs import AtariTrueModelEnv, make_atari_env
from gats_rl.envs.atari import decode_ale_state, load_game, pooled_frame, skipped_step
from gats_rl.planners import TreeSearchPolicy


def _episode(game, seed, steps=None, **env_kwargs):
    """A real episode of random play with the emulator states: the roots, actions and nexts."""
    env = make_atari_env(game, backend="ale", ale_state=True, **env_kwargs)
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    rows = []
    while steps is None or len(rows) < steps:
        td["action"] = torch.randint(env.num_actions, (1,), generator=gen)
        td = env.step(td)
        rows.append(td.select("pixels", "ale_state", "action", ("next", "pixels"), ("next", "ale_state"),
                              ("next", "reward"), ("next", "terminated")).clone())
        if td["next", "done"].any():
            break
        td = td["next"]
    return env, torch.cat(rows)


@pytest.mark.parametrize("game", ["Breakout", "Pong"])
def test_a_step_from_every_state_of_a_real_episode_is_the_real_env_s_step(game):
    # A whole episode of random play (both games end in it: Breakout's lives run out,
    # Pong's opponent reaches 21), every step replayed from its state in one batched call.
    env, real = _episode(game, seed=3)
    assert real["next", "terminated"][-1].item() and (real["next", "reward"] != 0).sum() >= 2
    model = AtariTrueModelEnv.from_env(env)
    out = model.step(real.select("pixels", "ale_state", "action").clone())
    assert torch.equal(out["next", "pixels"], real["next", "pixels"])
    assert torch.equal(out["next", "reward"], real["next", "reward"])
    assert torch.equal(out["next", "terminated"], real["next", "terminated"])
    assert torch.equal(out["next", "ale_state"], real["next", "ale_state"])
    assert not out["next", "truncated"].any()


def test_with_sticky_actions_a_step_from_a_state_repeats_the_real_env_s_step():
    # Sticky actions draw from the emulator's random generator, which the states then carry:
    # a step from a state sticks (or not) exactly as the real env's step did.
    env, real = _episode("Pong", seed=4, steps=300, sticky_actions=0.25)
    model = AtariTrueModelEnv.from_env(env)
    assert model.world_model.include_rng
    out = model.step(real.select("pixels", "ale_state", "action").clone())
    assert torch.equal(out["next", "pixels"], real["next", "pixels"])
    assert torch.equal(out["next", "ale_state"], real["next", "ale_state"])
    # A model without sticky actions keeps no random generator in its states: it refuses these rows.
    plain = make_atari_env("Pong", backend="ale", ale_state=True)
    with pytest.raises(ValueError, match="ale_state rows of"):
        AtariTrueModelEnv.from_env(plain).step(real.select("pixels", "ale_state", "action").clone())


def _replay(game, seed, actions):
    """A fresh real env, reset with ``seed``, stepped through ``actions``: its last step."""
    env = make_atari_env(game, backend="ale")
    env.set_seed(seed)
    td = env.reset()
    for a in actions:
        td["action"] = torch.tensor([a])
        td = env.step(td)
        last = td["next"].clone()
        td = td["next"]
    return last


def _q_net(n_actions):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Flatten(-3), torch.nn.Linear(4 * 84 * 84, n_actions))
    with torch.no_grad():
        net[1].weight.mul_(0.1)

    class Scaled(torch.nn.Module):
        def forward(self, pixels):
            return net(pixels.float() / 255.0)

    return QValueActor(TensorDictModule(Scaled(), ["pixels"], ["action_value"]), in_keys=["pixels"],
                       spec=None, action_space="categorical")


def test_every_node_of_a_depth_2_tree_is_the_real_game_after_its_actions_and_xi_is_brute_force():
    seed, prefix = 5, 40
    env, real = _episode("Pong", seed=seed, steps=prefix)
    roots = real[-2:]["next"].select("pixels", "ale_state")  # the states after 39 and 40 real steps
    taken = real["action"].tolist()
    model = AtariTrueModelEnv.from_env(env)
    q, gamma = _q_net(env.num_actions), 0.99
    planner = TreeSearchPolicy(model, q, depth=2, gamma=gamma, return_tree=True)
    out = planner(roots.clone())
    levels = out.get_non_tensor("search_tree")
    A = env.num_actions
    first, second = levels[0], levels[1]
    assert first.batch_size[0] == 2 * A and second.batch_size[0] == 2 * A * A
    # Each node's frames, reward and game-over flag: a fresh real env replaying the root's
    # real actions and then the node's path.
    brute = torch.zeros(2, A)
    for r, root_steps in enumerate((prefix - 1, prefix)):
        for a in range(A):
            one = _replay("Pong", seed, taken[:root_steps] + [a])
            row = first[r * A + a]
            assert torch.equal(row["next", "pixels"], one["pixels"][0]), (r, a)
            assert row["next", "reward"].item() == one["reward"].item()
            assert row["next", "terminated"].item() == one["terminated"].item()
            leaf_best = -float("inf")
            for b in range(A):
                two = _replay("Pong", seed, taken[:root_steps] + [a, b])
                row2 = second[(r * A + a) * A + b]
                assert torch.equal(row2["next", "pixels"], two["pixels"][0]), (r, a, b)
                assert row2["next", "reward"].item() == two["reward"].item()
                qv = q(TensorDict(pixels=two["pixels"], batch_size=[1]))["action_value"].max().item()
                leaf_best = max(leaf_best, two["reward"].item() + gamma * qv)
            brute[r, a] = one["reward"].item() + gamma * leaf_best
    torch.testing.assert_close(out["plan_value"], brute, rtol=1e-5, atol=1e-5)


def test_the_planner_on_the_real_game_runs_in_a_torchrl_collector():
    env = make_atari_env("Pong", backend="ale", ale_state=True, action_set="reduced")
    model = AtariTrueModelEnv.from_env(env)
    assert model.action_names == ("NOOP", "RIGHT", "LEFT")
    planner = TreeSearchPolicy(model, _q_net(3), depth=1, gamma=0.99)
    collector = Collector(env, planner, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch["plan_value"].shape == (1, 8, 3)
        assert torch.equal(batch["action"].reshape(-1), batch["plan_value"].reshape(-1, 3).argmax(-1))


def test_a_step_that_shows_one_screen_pools_that_screen_alone():
    # frame_skip=1: the frame is the screen after the step, not its max with an older one.
    ale = load_game("pong", seed=0)
    ale.reset_game()
    pool = np.zeros((2, *ale.getScreenDims()), dtype=np.uint8)
    import ale_py

    for _ in range(60):
        skipped_step(ale, ale_py.Action.RIGHT, 1, pool)
    screen = np.zeros_like(pool[0])
    ale.getScreenGrayscale(screen)
    assert np.array_equal(pool[0], screen) and np.array_equal(pool[1], screen)
    env = make_atari_env("Pong", backend="ale", frame_skip=1, noop_max=0)
    env.set_seed(0)
    td = env.reset()
    first = td["pixels"][0, -1].clone()
    for _ in range(60):
        td["action"] = torch.tensor([1])
        td = env.step(td)["next"]
    frame = td["pixels"][0, -1]
    ale = env._backend.ales[0]
    ale.getScreenGrayscale(screen)
    assert torch.equal(frame, torch.from_numpy(pooled_frame(np.stack([screen, screen]))))
    assert not torch.equal(frame, first)


def test_bad_input_is_refused_naming_the_value():
    with pytest.raises(ValueError, match="mode 5 is not available for 'pong'"):
        AtariTrueModelEnv("Pong", mode=5)
    with pytest.raises(ValueError, match="only the 'ale' backend"):
        make_atari_env("Pong", num_envs=2, backend="vector", ale_state=True)
    pong = AtariTrueModelEnv("Pong")
    bad = pong.reset()
    bad["action"] = torch.tensor(0)
    short = bad.clone()
    short["ale_state"] = bad["ale_state"][:-64]
    with pytest.raises(ValueError, match="ale_state rows of"):
        pong.step(short)
    zero = bad.clone()
    zero["ale_state"].zero_()
    with pytest.raises(ValueError, match="does not hold an ALE state"):
        pong.step(zero)
    with pytest.raises(ValueError, match="does not hold an ALE state"):
        decode_ale_state(np.zeros(16, dtype=np.uint8))
    with pytest.raises(TypeError, match="takes an AtariEnv"):
        AtariTrueModelEnv.from_env(pong)
