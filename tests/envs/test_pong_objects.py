"""Reading Pong's ball and paddles from frames, and the scripted tracker policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from gats_rl.envs import make_atari_env
from gats_rl.envs.pong_objects import PongTracker, read_pong


def _frame(ball=(40, 50), paddle=(30, 37), cpu=(60, 67)):
    """A Pong-like 84x84 frame: background 87, walls, paddles at their columns, a 2x2 ball."""
    f = torch.full((84, 84), 87, dtype=torch.uint8)
    f[9:14] = 236
    f[77:] = 236
    f[paddle[0]:paddle[1] + 1, 73:76] = 147
    f[cpu[0]:cpu[1] + 1, 8:11] = 148
    if ball is not None:
        x, y = ball
        f[y:y + 2, x:x + 2] = 224
    return f


def test_read_pong_finds_drawn_objects_exactly_on_both_scales():
    frames = torch.stack([_frame(), _frame(ball=(20, 70), paddle=(50, 57)), _frame(ball=None)])
    for x in (frames, frames.float() / 127.5 - 1):  # uint8, and the generator's [-1, 1]
        out = read_pong(x)
        torch.testing.assert_close(out["ball"][:2], torch.tensor([[40.5, 50.5], [20.5, 70.5]]))
        assert out["ball_seen"].tolist() == [True, True, False] and out["ball"][2].isnan().all()
        torch.testing.assert_close(out["paddle"], torch.tensor([33.5, 53.5, 33.5]))
        torch.testing.assert_close(out["cpu_paddle"], torch.tensor([63.5, 63.5, 63.5]))
        assert out["paddle_height"].tolist() == [8, 8, 8] and out["cpu_paddle_height"].tolist() == [8, 8, 8]
    assert read_pong(_frame(cpu=(60, 63)))["cpu_paddle_height"].item() == 4
    with pytest.raises(ValueError, match="84x84"):
        read_pong(torch.zeros(2, 80, 80))


def test_read_pong_on_real_frames_follows_a_ball_that_moves_a_few_pixels_a_step():
    env = make_atari_env("Pong", num_envs=1)
    env.set_seed(0)
    # The actions from a seeded generator, not the spec's rand(): that draws from torch's
    # global stream, whose state depends on which tests ran before on this worker, and one
    # such draw left the CPU paddle behind the wall for 21% of the frames.
    actions = torch.Generator().manual_seed(0)
    td = env.reset()
    frames = []
    for _ in range(300):
        td["action"] = torch.randint(0, env.action_spec.space.n, env.action_spec.shape, generator=actions)
        td = env.step(td)["next"].clone()
        frames.append(td["pixels"][0, -1])
    env.close()
    out = read_pong(torch.stack(frames))
    assert out["paddle_seen"].all() and float(out["cpu_paddle_seen"].float().mean()) > 0.7
    # (it goes behind a wall at times: 0.76-0.97 of the frames over action seeds 0-11)
    seen = out["ball_seen"]
    assert 0.3 < float(seen.float().mean()) < 1.0  # the ball is in play most of the time, not always
    both = seen[1:] & seen[:-1]
    step = (out["ball"][1:] - out["ball"][:-1]).norm(dim=-1)[both]
    assert float(step.median()) < 6 and float(step.median()) > 0.5  # a ball's move, not noise or a jump


def test_tracker_moves_toward_the_ball_and_explores_at_eps():
    tracker = PongTracker(6, eps=0.0, up=2, down=3, stay=0)
    frames = torch.stack([_frame(ball=(40, 20), paddle=(40, 47)), _frame(ball=(40, 70), paddle=(40, 47)),
                          _frame(ball=(40, 43), paddle=(40, 47)), _frame(ball=None)])
    td = TensorDict({"pixels": frames.unsqueeze(1).expand(-1, 4, -1, -1)}, [4])
    assert tracker(td)["action"].tolist() == [2, 3, 0, 0]  # up, down, within the dead zone, no ball
    noisy = PongTracker(6, eps=1.0, seed=3)
    big = TensorDict({"pixels": frames[:1].unsqueeze(1).expand(600, 4, -1, -1)}, [600])
    counts = torch.bincount(noisy(big)["action"], minlength=6)
    assert counts.min() > 60  # uniform over the 6 actions
    with pytest.raises(ValueError, match="eps must be in"):
        PongTracker(6, eps=1.5)


def test_collect_with_the_tracker_scores_and_concedes(tmp_path, capsys):
    from gats_rl.cli import main
    from gats_rl.data.frames import load_frame_buffer

    assert main(["collect", "--game", "Pong", "--frames", "4000", "--out", str(tmp_path / "t"), "--policy",
                 "tracker", "--seed", "0"]) == 0
    buf, meta = load_frame_buffer(tmp_path / "t")
    r = buf[torch.arange(len(buf))]["next", "reward"].reshape(-1)
    assert int((r > 0).sum()) >= 4 and int((r < 0).sum()) >= 4  # a random agent scores ~1 in 4000 frames
    assert meta["policy"] == "tracker" and meta["eps"] == 0.1  # the default eps, as used
    assert main(["collect", "--game", "Breakout", "--frames", "10", "--out", str(tmp_path / "b"), "--policy",
                 "tracker"]) == 2
    assert "the tracker policy reads Pong's ball and paddle from the frames; it cannot play 'Breakout'" in \
        capsys.readouterr().err


def _cpu_paddle_heights(mode, difficulty):
    env = make_atari_env("Pong", mode=mode, difficulty=difficulty, backend="ale")
    env.set_seed(0)
    gen = torch.Generator().manual_seed(0)
    td, heights = env.reset(), []
    for _ in range(200):
        td["action"] = torch.randint(env.num_actions, (1,), generator=gen)
        td = env.step(td)["next"]
        heights.append(read_pong(td["pixels"][0, -1])["cpu_paddle_height"])
    env.close()
    h = torch.stack(heights)
    return h[h > 0].float().median()


def test_difficulty_1_halves_the_computer_s_paddle_as_read_from_the_frames():
    # (the paper's domain transfer: mode 1 / difficulty 1; a whole paddle reads 7 rows at 84x84)
    full, half = _cpu_paddle_heights(0, 0), _cpu_paddle_heights(1, 1)
    assert 6 <= full <= 7 and 3 <= half <= 4  # (the median: a paddle at a wall shows fewer rows)
