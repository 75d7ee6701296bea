"""The offline GDM pipeline: ``gats-rl collect`` and ``gats-rl gdm train|eval|rollouts``.

Real ALE Pong frames (a few hundred), a reduced-width generator/critic and a handful
of iterations: these check the plumbing (buffers, logs, checkpoints, resume, the
divergence guard, evaluation outputs), not that the GDM learns Pong (see
``tests/test_gdm.py`` for learning on a synthetic game).
"""

from __future__ import annotations

import copy
import json

import matplotlib.image
import pytest
import torch

from gats_rl.checkpoint import load_checkpoint
from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.data.frames import collect_frames, load_frame_buffer
from gats_rl.data.samplers import sample_sequences
from gats_rl.trainers.gdm import GDMDivergenceError, GDMTrainer
from gats_rl.value.dqn import load_dqn_policy
from gats_rl.world_model import read_scalar_csv, rollout_grid_size

SMALL = [
    "world_model.model.generator_channels=[8,8,16,16,32,32,32]", "world_model.model.critic_channels=[8,16,16,8]",
    "world_model.model.critic_hidden=[32,18]", "world_model.model.rp_num_cells=[8,8,8]", "world_model.model.rp_hidden=[16]",
    "world_model.batch_size=8", "logger.log_interval=2", "logger.image_interval=2", "logger.test_sequences=4",
    "logger.image_sequences=2", "logger.progress=false", "checkpoint.every_iterations=2",
]
TRAIN_FRAMES, TEST_FRAMES = 300, 200


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("gdm_data")
    # Episodes cut at 100 agent steps (400 emulator frames), so a few hundred frames
    # hold several episode ends; a random Pong game lasts ~800 steps.
    meta = collect_frames("Pong", TRAIN_FRAMES, root / "train", seed=1, atari={"max_episode_frames": 400},
                          frames_per_batch=128, progress=False)
    assert main(["collect", "--game", "Pong", "--frames", str(TEST_FRAMES), "--out", str(root / "test"),
                 "--seed", "2"]) == 0
    return {"train": root / "train", "test": root / "test", "meta": meta}


def _cfg(*extra):
    return load_config("gdm_pong", [*SMALL, *extra])


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("gdm_run") / "run"
    trainer = GDMTrainer(_cfg("train.iterations=4"), run, data["train"], data["test"])
    summary = trainer.train()
    return run, trainer, summary


# ----------------------------------------------------------------------- collect
def test_collect_writes_time_ordered_buffer_with_episode_ends(data):
    rb, meta = load_frame_buffer(data["train"])
    assert meta == data["meta"]
    assert {k: meta[k] for k in ("game", "mode", "difficulty", "frames", "policy", "seed")} == {
        "game": "Pong", "mode": None, "difficulty": None, "frames": TRAIN_FRAMES, "policy": "random", "seed": 1}
    assert len(rb) == TRAIN_FRAMES
    td = rb[torch.arange(TRAIN_FRAMES)]
    assert td["pixels"].shape == (TRAIN_FRAMES, 4, 84, 84) and td["pixels"].dtype == torch.uint8
    assert td["next", "pixels"].shape == (TRAIN_FRAMES, 4, 84, 84)  # rebuilt by CompactNextFrames
    assert int(td["action"].min()) >= 0 and int(td["action"].max()) < meta["num_actions"] == 6
    done = td["next", "done"].reshape(-1)
    ends = torch.nonzero(done).reshape(-1)
    # Truncated at 400 emulator frames, of which up to 30 went to no-op starts.
    assert len(ends) == meta["episodes"] == 3
    assert (torch.diff(ends, prepend=ends.new_tensor([-1])) <= 100).all() and (ends >= 90).all()
    # Time order: each step's state is the previous step's next state, except after a reset.
    same = (td["pixels"][1:] == td["next", "pixels"][:-1]).flatten(1).all(1)
    assert same[~done[:-1]].all() and not same[done[:-1]].any()

    test_rb, test_meta = load_frame_buffer(data["test"])
    assert len(test_rb) == TEST_FRAMES and test_meta["seed"] == 2


def test_sampled_sequences_stay_inside_episodes(data):
    rb, _ = load_frame_buffer(data["train"])
    seqs = sample_sequences(rb, 256, 4, generator=torch.Generator().manual_seed(0))
    done = seqs["next", "done"].squeeze(-1)
    assert not done[:, :-1].any()  # a done may only close a window
    assert (seqs["pixels"][:, 1:] == seqs["next", "pixels"][:, :-1]).all()
    starts = seqs["collector", "traj_ids"][:, 0]
    assert (seqs["collector", "traj_ids"] == starts[:, None]).all()


# ----------------------------------------------------------------------- train
def test_train_writes_logs_images_and_loadable_checkpoint(trained):
    run, trainer, summary = trained
    assert summary["iteration"] == 4 and summary["rollbacks"] == 0
    rows = (run / "logs" / "scalars" / "train" / "l2.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [2, 4]
    for name in ("train/loss_generator", "train/loss_critic", "train/wasserstein", "train/loss_reward",
                 "test/l2", "test/l2_copy_last", "time/iteration_s"):
        assert (run / "logs" / "scalars" / f"{name}.csv").exists(), name
    steps, values = read_scalar_csv(run, "test/l2")
    assert steps == [2, 4] and all(v > 0 for v in values)
    h, w = matplotlib.image.imread(run / "curves.png").shape[:2]
    assert (w, h) == (1700, 360)  # the four training-curve panels
    for it in (2, 4):
        png = matplotlib.image.imread(run / "images" / f"iter_{it:07d}.png")
        assert png.shape[0] > png.shape[1] > 100  # 2 sequences x (real, generated) rows, 3 columns
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["counters"]["iteration"] == 4
    assert state["data"]["num_actions"] == 6 and state["config"]["world_model"]["model"]["generator_channels"][0] == 8
    for key, value in trainer.generator.state_dict().items():
        assert torch.equal(state["generator"][key], value), key


def test_resume_continues_the_iteration_count(trained, tmp_path):
    run, _, _ = trained
    before = load_checkpoint(run / "checkpoint.pt")
    assert main(["gdm", "train", "--run-dir", str(run), "--resume", "train.iterations=6"]) == 0
    after = load_checkpoint(run / "checkpoint.pt")
    assert after["counters"]["iteration"] == 6
    assert not torch.equal(after["generator"]["encoder.0.0.weight"], before["generator"]["encoder.0.0.weight"])
    steps = [int(r.split(",")[0]) for r in (run / "logs" / "scalars" / "train" / "l2.csv").read_text().split()]
    assert steps == [2, 4, 6]  # appended to, not restarted
    assert (run / "images" / "iter_0000006.png").exists()
    # Another architecture cannot resume this run.
    assert main(["gdm", "train", "--run-dir", str(run), "--resume", "train.iterations=8",
                 "world_model.model.noise_dim=10"]) == 2


# ----------------------------------------------------------------------- guard
def test_nan_loss_rolls_back_to_last_good_checkpoint(data, tmp_path, capsys):
    run = tmp_path / "run"
    trainer = GDMTrainer(_cfg("train.iterations=5"), run, data["train"], data["test"])
    seen = {"injected": False}

    def hook(iteration, out):
        if iteration == 3 and not seen["injected"]:
            seen["injected"] = True
            seen["good"] = load_checkpoint(run / "checkpoint.pt")  # written at iteration 2
            out["loss_generator"] = out["loss_generator"] * float("nan")

    rollback = trainer._rollback

    def spy(reason, bar=None):  # the state right after the rollback
        rollback(reason, bar)
        seen["after_rollback"] = {k: v.clone() for k, v in trainer.generator.state_dict().items()}
        seen["critic_after"] = {k: v.clone() for k, v in trainer.critic.state_dict().items()}
        seen["opt_after"] = copy.deepcopy(trainer.learner.opt_generator.state_dict())
        seen["iteration_after"] = trainer.counters["iteration"]

    trainer.loss_hook, trainer._rollback = hook, spy
    summary = trainer.train()
    assert summary["iteration"] == 5 and summary["rollbacks"] == 1
    assert seen["good"]["counters"]["iteration"] == seen["iteration_after"] == 2
    for key, value in seen["good"]["generator"].items():
        assert torch.equal(seen["after_rollback"][key], value), key
    for key, value in seen["good"]["critic"].items():
        assert torch.equal(seen["critic_after"][key], value), key
    assert torch.equal(seen["opt_after"]["state"][0]["exp_avg"], seen["good"]["opt_generator"]["state"][0]["exp_avg"])
    msg = "divergence at iteration 3: loss_generator is nan; rolled back to the last good checkpoint (iteration 2)"
    assert msg in capsys.readouterr().out
    assert msg in (run / "events.log").read_text()
    assert (run / "logs" / "scalars" / "guard" / "rollback.csv").read_text().split() == ["3,1.0"]


def test_exploding_critic_stops_after_max_rollbacks(data, tmp_path, capsys):
    run = tmp_path / "run"
    # A critic learning rate of 1e6 blows the (unconstrained) BatchNorm scales up at once.
    args = ["gdm", "train", "--data", str(data["train"]), "--run-dir", str(run), *SMALL, "train.iterations=6",
            "world_model.optim.critic.lr=1e6", "guard.max_rollbacks=2", "guard.max_abs_wasserstein=100"]
    assert main(args) == 1
    err = capsys.readouterr()
    assert "training diverged 3 times (guard.max_rollbacks = 2)" in err.err
    # It blows up in the first iteration, before any checkpoint: back to the initial weights.
    assert err.out.count("rolled back to the initial state (iteration 0)") == 3
    assert "|wasserstein|" in err.out or "is nan" in err.out or "is inf" in err.out
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["counters"]["rollbacks"] == 3
    with pytest.raises(GDMDivergenceError):
        GDMTrainer(load_config("gdm_pong", [*SMALL, "train.iterations=6", "world_model.optim.critic.lr=1e6",
                                            "guard.max_rollbacks=0", "guard.max_abs_wasserstein=100"]),
                   tmp_path / "run2", data["train"]).train()


# ----------------------------------------------------------------------- eval, rollouts
@pytest.fixture(scope="module")
def dqn_run(tmp_path_factory):
    """A real (barely trained) DQNTrainer run on Pong, for --dqn and --policy."""
    from gats_rl.trainers.dqn import DQNTrainer

    run = tmp_path_factory.mktemp("dqn") / "run"
    cfg = load_config("dqn_pong", [
        "collector.total_frames=64", "collector.init_random_frames=32", "updates.learning_starts=32",
        "buffer.size=256", "buffer.storage=tensor", "eval.every_frames=0", "checkpoint.every_frames=0",
        "checkpoint.save_buffer=false", "logger.progress=false"])
    trainer = DQNTrainer(cfg, run)
    trainer.train()
    return run, trainer


def test_dqn_checkpoint_loads_as_policy_and_collects(dqn_run, tmp_path):
    run, trainer = dqn_run
    q, _ = load_dqn_policy(run)
    x = torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8)
    from tensordict import TensorDict

    with torch.no_grad():
        ref = trainer.q(TensorDict({"pixels": x}, [5]))["action_value"]
        got = q(TensorDict({"pixels": x}, [5]))["action_value"]
    assert torch.allclose(ref, got)
    meta = collect_frames("Pong", 40, tmp_path / "dqn_data", policy=str(run), eps=0.0, progress=False)
    assert meta["policy"] == str(run) and meta["frames"] == 40
    rb, _ = load_frame_buffer(tmp_path / "dqn_data")
    td = rb[torch.arange(40)]
    with torch.no_grad():
        greedy = q(TensorDict({"pixels": td["pixels"]}, [40]))["action_value"].argmax(-1)
    assert torch.equal(td["action"], greedy)  # eps = 0: every action is the DQN's


def test_eval_writes_json_and_plots(trained, data, dqn_run, tmp_path):
    run, _, _ = trained
    out = tmp_path / "eval"
    assert main(["gdm", "eval", "--run-dir", str(run), "--data", str(data["test"]), "--dqn", str(dqn_run[0]),
                 "--steps", "8", "--sequences", "16", "--out", str(out)]) == 0
    res = json.loads((out / "eval.json").read_text())
    for key in ("l1", "l2", "copy_last_l1", "copy_last_l2"):
        assert len(res[key]) == 8 and all(v >= 0 for v in res[key]), key
    assert res["copy_last_l2"][7] >= res["copy_last_l2"][0]  # the baseline falls behind as the ball moves
    rp = res["reward_predictor"]
    conf = torch.tensor(rp["confusion"])
    assert conf.shape == (3, 3) and int(conf.sum()) == rp["transitions"] == TEST_FRAMES
    assert rp["mistakes_per_1000"] == pytest.approx(1000 * (1 - conf.diagonal().sum().item() / TEST_FRAMES))
    assert len(rp["recall"]) == 3
    qd = res["q_relative_deviation"]
    assert len(qd["gdm_mean"]) == len(qd["copy_last_ratio_of_means"]) == 8
    assert all(v >= 0 for v in qd["gdm_median"])
    for png in ("l1_l2.png", "confusion.png", "q_deviation.png"):
        assert (out / png).stat().st_size > 1000, png


def test_rollouts_png_has_grid_size(trained, data, tmp_path):
    run, _, _ = trained
    out = tmp_path / "rollouts.png"
    assert main(["gdm", "rollouts", "--run-dir", str(run), "--data", str(data["test"]), "--out", str(out)]) == 0
    h, w = matplotlib.image.imread(out).shape[:2]
    assert (w, h) == rollout_grid_size(8, 5) == (660, 840)


# ----------------------------------------------------------------------- bad input
def test_bad_inputs_exit_2_with_a_clear_message(data, tmp_path, capsys):
    assert main(["gdm", "train", "--data", str(tmp_path / "missing"), "--run-dir", str(tmp_path / "r")]) == 2
    assert "holds no collected frames" in capsys.readouterr().err
    assert main(["collect", "--game", "NotAGame", "--frames", "10", "--out", str(tmp_path / "x")]) == 2
    assert "unknown Atari game 'NotAGame'" in capsys.readouterr().err
    assert main(["collect", "--game", "Pong", "--frames", "10", "--out", str(data["train"])]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["gdm", "eval", "--run-dir", str(tmp_path / "nope"), "--data", str(data["test"])]) == 2
    assert "holds no checkpoint.pt" in capsys.readouterr().err
    assert main(["collect", "--game", "Pong", "--mode", "99", "--frames", "10", "--out", str(tmp_path / "y")]) == 2
    assert "mode 99 is not available" in capsys.readouterr().err
    assert main(["gdm", "train", "--data", str(data["train"]), "--run-dir", str(tmp_path / "r2"),
                 "world_model.autocast=fp8"]) == 2
    assert "autocast must be null or one of ('bfloat16',), got 'fp8'" in capsys.readouterr().err


def test_bf16_autocast_training_runs_and_learns_like_fp32(data, tmp_path):
    """``world_model.autocast=bfloat16``: the step runs under autocast (bf16 activations), the
    checkpoint stays float32, and the training L2 falls as far as in float32."""
    l2 = {}
    for autocast in ("null", "bfloat16"):
        seen = l2.setdefault(autocast, [])
        trainer = GDMTrainer(_cfg("train.iterations=15", f"world_model.autocast={autocast}", "checkpoint.every_iterations=0",
                                  "logger.image_interval=0", "world_model.optim.generator.lr=2e-3"),
                             tmp_path / autocast, data["train"], data["test"],
                             loss_hook=lambda it, out, seen=seen: seen.append(float(out["l2"])))
        calls = []
        handle = trainer.generator.register_forward_hook(lambda m, i, o, calls=calls: calls.append(o.dtype))
        trainer.train()
        handle.remove()
        assert (torch.bfloat16 in calls) == (autocast == "bfloat16")
    state = load_checkpoint(tmp_path / "bfloat16" / "checkpoint.pt")
    assert all(v.dtype == torch.float32 for v in state["generator"].values() if v.is_floating_point())
    first, last = (sum(x[:3]) / 3 for x in l2.values()), (sum(x[-3:]) / 3 for x in l2.values())
    (first32, first16), (last32, last16) = first, last
    assert last16 < 0.7 * first16 and last32 < 0.7 * first32, l2
    assert last16 < 1.5 * last32, l2
