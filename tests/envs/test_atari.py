import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import RandomPolicy, check_env_specs

from gats_rl.envs import AtariEnv, atari_game_info, make_atari_env

PAPER_GAMES = ["Pong", "Breakout", "Asterix", "CrazyClimber", "Freeway"]


def random_actions(n_steps, n_envs, n_actions, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, n_actions, (n_steps, n_envs), generator=g)


def play(env, actions):
    """Steps ``env`` through ``actions`` [T, N], resetting finished envs; returns the stacked data."""
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = a
        data, td = env.step_and_maybe_reset(td)
        out.append(data.clone())
    return torch.stack(out)


@pytest.mark.parametrize("game", PAPER_GAMES)
def test_check_env_specs_paper_games(game):
    env = make_atari_env(game, num_envs=2)
    check_env_specs(env)
    assert env.observation_spec["pixels"].shape == (2, 4, 84, 84)
    assert env.observation_spec["pixels"].dtype == torch.uint8


@pytest.mark.parametrize("backend", ["ale", "vector"])
def test_check_env_specs_backends_and_one_hot(backend):
    check_env_specs(make_atari_env("Pong", num_envs=2, backend=backend, action_encoding="one_hot"))


def test_mode_and_difficulty_use_ale_and_pass_specs():
    env = make_atari_env("Pong", mode=1, difficulty=1, num_envs=2)
    assert env.backend_name == "ale"
    check_env_specs(env)


@pytest.mark.parametrize("setting", ["difficulty", "mode"])
def test_difficulty_and_mode_change_the_game(setting):
    """Pong's difficulty 1 and mode 1 (the paper's domain-transfer settings) play
    differently from the defaults under the same seed and actions."""
    acts = random_actions(120, 1, 6)
    frames = {}
    for value in (0, 1):
        env = make_atari_env("Pong", num_envs=1, noop_max=0, **{setting: value})
        env.set_seed(0)
        frames[value] = play(env, acts)["next", "pixels"]
    assert not torch.equal(frames[0], frames[1])


def test_unknown_game_lists_the_games():
    with pytest.raises(ValueError, match="unknown Atari game 'Pnog'.*pong"):
        make_atari_env("Pnog")


@pytest.mark.parametrize("what, kwargs", [("mode", dict(mode=7)), ("difficulty", dict(difficulty=9))])
def test_mode_or_difficulty_the_game_lacks(what, kwargs):
    info = atari_game_info("Pong")
    allowed = list(info["modes"] if what == "mode" else info["difficulties"])
    with pytest.raises(ValueError, match=rf"{what} {list(kwargs.values())[0]} is not available for 'pong'.*{allowed}".replace("[", r"\[").replace("]", r"\]")):
        make_atari_env("Pong", **kwargs)


def test_game_name_spellings():
    for name in ("CrazyClimber", "crazy_climber", "ALE/CrazyClimber-v5"):
        assert atari_game_info(name)["rom"] == "crazy_climber"


def test_reduced_action_set_is_stay_up_down_for_pong():
    env = make_atari_env("Pong", action_set="reduced")
    assert env.action_names == ("NOOP", "RIGHT", "LEFT") and env.action_spec.space.n == 3
    with pytest.raises(ValueError, match="no reduced action set"):
        make_atari_env("Asterix", action_set="reduced")
    with pytest.raises(ValueError, match="not an ALE action"):
        make_atari_env("Pong", action_set=["NOOP", "JUMP"])


@pytest.mark.parametrize("backend", ["ale", "vector"])
def test_seeded_runs_repeat(backend):
    acts = random_actions(150, 2, 6)
    runs = []
    for _ in range(2):
        env = make_atari_env("Pong", num_envs=2, backend=backend, sticky_actions=0.25)
        env.set_seed(123)
        runs.append(play(env, acts))
    assert torch.equal(runs[0]["next", "pixels"], runs[1]["next", "pixels"])
    assert torch.equal(runs[0]["next", "reward_raw"], runs[1]["next", "reward_raw"])


def test_rewards_are_clipped_and_raw_and_episode_returns_add_up():
    # Breakout at random scores 1, 4 and 7 point bricks within a few hundred steps.
    env = make_atari_env("Breakout", num_envs=2, fire_reset=True)
    env.set_seed(0)
    data = play(env, random_actions(600, 2, env.num_actions))
    raw, clipped = data["next", "reward_raw"], data["next", "reward"]
    assert raw.abs().sum() > 0
    assert torch.equal(clipped, raw.sign())
    # Running returns: the clipped sum since the last reset.
    done = data["next", "done"]
    ep = data["next", "episode_reward"]
    for i in range(2):
        running = 0.0
        for t in range(data.shape[0]):
            running += clipped[t, i].item()
            assert ep[t, i].item() == pytest.approx(running)
            if done[t, i]:
                running = 0.0


def test_ale_backend_matches_gymnasium_preprocessing():
    """Same frames as gymnasium's AtariPreprocessing + FrameStackObservation (no-op starts off)."""
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)
    genv = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0)
    genv = gym.wrappers.AtariPreprocessing(genv, noop_max=0, frame_skip=4, screen_size=84, grayscale_obs=True)
    genv = gym.wrappers.FrameStackObservation(genv, 4)
    gobs, _ = genv.reset(seed=0)
    env = make_atari_env("Pong", backend="ale", noop_max=0)
    env.set_seed(0)
    td = env.reset()
    # gymnasium pads the first stack with zeros, this env repeats the first frame: compare the newest.
    assert np.array_equal(td["pixels"][0, -1].numpy(), gobs[-1])
    for a in random_actions(40, 1, 6)[:, 0].tolist():
        gobs, *_ = genv.step(a)
        td["action"] = torch.tensor([a])
        _, td = env.step_and_maybe_reset(td)
    assert np.array_equal(td["pixels"][0].numpy(), gobs)


def test_fused_step_equals_torchrl_generic_step():
    acts = random_actions(120, 2, 6)
    outs = []
    for fused in (True, False):
        env = make_atari_env("Pong", num_envs=2, max_episode_frames=200)  # truncation every 50 steps
        env.set_seed(5)
        if not fused:
            env._step_and_maybe_reset = lambda td, env=env: EnvBase._step_and_maybe_reset(env, td)
        outs.append(play(env, acts))
    a, b = outs
    assert a["next", "truncated"].any()
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_the_episode_frame_limit_truncates_and_does_not_terminate():
    # Pong cannot end in 200 frames (a game needs 21 points): the limit's cut is a truncation.
    env = make_atari_env("Pong", num_envs=1, max_episode_frames=200)
    env.set_seed(0)
    td = env.reset()
    for _ in range(80):
        td = env.rand_step(td)
        if td["next", "done"].any():
            break
        td = td["next"]
    assert td["next", "done"].all() and td["next", "truncated"].all() and not td["next", "terminated"].any()


def test_collector_runs_the_env():
    env = make_atari_env("Pong", num_envs=2, max_episode_frames=400)
    col = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=128, total_frames=256, device="cpu")
    batches = list(col)
    col.shutdown()
    assert sum(b.numel() for b in batches) == 256
    b = batches[-1]
    assert b["pixels"].dtype == torch.uint8 and b["pixels"].shape[-3:] == (4, 84, 84)
    # The next stack is the current stack shifted by one frame.
    assert torch.equal(b["next", "pixels"][..., :3, :, :], b["pixels"][..., 1:, :, :])
    assert b["next", "done"].any()


def test_bad_arguments():
    with pytest.raises(ValueError, match="sticky_actions"):
        AtariEnv("Pong", sticky_actions=1.5)
    with pytest.raises(ValueError, match="backend"):
        AtariEnv("Pong", backend="gpu")
    with pytest.raises(ValueError, match="cannot set a mode"):
        AtariEnv("Pong", mode=1, backend="vector")
    with pytest.raises(ValueError, match="num_threads must be >= 1.*got 0"):
        AtariEnv("Pong", num_envs=2, num_threads=0)
    with pytest.raises(ValueError, match="num_threads=2 sets the 'vector' backend"):
        AtariEnv("Pong", backend="ale", num_threads=2)
    with pytest.raises(ValueError, match="pin_threads pins the 'vector' backend's worker threads; the 'ale'"):
        AtariEnv("Pong", backend="ale", pin_threads=True)


def _threads_of_this_process() -> int:
    import os

    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self/task"), reason="counts threads through Linux /proc")
@pytest.mark.parametrize("num_envs, num_threads", [(8, None), (3, 3), (2, 1)])
def test_vector_backend_starts_the_worker_threads_it_says(num_envs, num_threads):
    """The vector backend starts one thread per usable core by default, never more than
    one per env, and a given number up to the machine's cores (ale-py's own cap)."""
    import gc
    import os

    if num_threads is None:
        expected = min(num_envs, len(os.sched_getaffinity(0)))
    else:
        expected = min(num_threads, os.cpu_count())
    gc.collect()  # other tests' envs, so that none ends its threads during the count below
    env = AtariEnv("Pong", num_envs=num_envs, backend="vector", num_threads=num_threads)
    assert env.num_threads == expected
    assert env.rollout(3).shape == (num_envs, 3)  # the pool steps every env
    # Counted as the threads that end with the env (a thread started once per process,
    # on the first env, would be miscounted by a count taken before it).
    with_env = _threads_of_this_process()
    del env
    gc.collect()
    assert with_env - _threads_of_this_process() == expected


def _thread_cores() -> dict[str, str]:
    """``Cpus_allowed_list`` of each thread of this process (Linux ``/proc``)."""
    import os

    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/status") as f:
                out[tid] = next(line.split()[1] for line in f if line.startswith("Cpus_allowed_list"))
        except FileNotFoundError:  # a thread that ended meanwhile
            pass
    return out


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self/task"), reason="reads thread affinity through Linux /proc")
@pytest.mark.parametrize("pin", [True, False])
def test_pin_threads_pins_each_emulator_thread_to_its_own_core(pin):
    import gc
    import os

    warm = AtariEnv("Pong", num_envs=2, backend="vector", num_threads=1)  # threads started once per process
    del warm
    gc.collect()
    before = _thread_cores()
    env = AtariEnv("Pong", num_envs=4, backend="vector", num_threads=2, pin_threads=pin)
    assert env.rollout(2).shape == (4, 2)
    new = [cores for tid, cores in _thread_cores().items() if tid not in before]
    assert len(new) == env.num_threads == min(2, os.cpu_count())
    usable = sorted(os.sched_getaffinity(0))
    if pin:  # one core each, from the first this process may use
        assert sorted(new) == sorted(str(usable[i % len(usable)]) for i in range(len(new)))
    else:
        assert set(new) == {before[str(os.getpid())]}  # as this process's main thread
    del env
    gc.collect()
