"""GDMTrainer (`gats-rl gdm train`): logs, checkpoints, resume, divergence guard, bf16, bad inputs."""

from __future__ import annotations

import copy

import matplotlib.image
import pytest
import torch

from gats_rl.checkpoint import load_checkpoint
from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.trainers.gdm import GDMDivergenceError, GDMTrainer
from gats_rl.world_model import read_scalar_csv
from gats_rl.world_model.learner import cpu_has_native_bf16
from tests.helpers import (
    GDM_TRAIN_SMALL,
    gdm_train_cfg,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")

# Where bf16 is emulated (no AMX / AVX-512 BF16: an AVX2 AMD EPYC), bf16 work is ~18x slower
# and the bf16 training test took 1.5-3.5 min, so there it joins the slow set (-m slow). The
# bf16 gradient and planning tests (tests/objectives, tests/envs) still run everywhere.
slow_where_bf16_is_emulated = (lambda test: test) if cpu_has_native_bf16() else pytest.mark.slow


# ----------------------------------------------------------------------- train
def test_train_writes_logs_images_and_loadable_checkpoint(trained):
    run, trainer, summary = trained
    assert summary["iteration"] == 4 and summary["rollbacks"] == 0
    rows = (run / "logs" / "scalars" / "train" / "l2.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [2, 4]
    for name in ("train/loss_generator", "train/loss_critic", "train/wasserstein", "train/loss_reward",
                 "test/l2", "test/l2_copy_last", "time/iteration_s", "train/l2_changed", "test/l2_changed",
                 "test/l2_changed_copy_last"):
        assert (run / "logs" / "scalars" / f"{name}.csv").exists(), name
    steps, values = read_scalar_csv(run, "test/l2")
    assert steps == [2, 4] and all(v > 0 for v in values)
    h, w = matplotlib.image.imread(run / "curves.png").shape[:2]
    assert (w, h) == (2100, 360)  # the five training-curve panels
    # on what moves, copy-last is no free win: its changed-pixel error is the size of the change
    assert all(v > 0.01 for v in read_scalar_csv(run, "test/l2_changed_copy_last")[1])
    for it in (2, 4):
        png = matplotlib.image.imread(run / "images" / f"iter_{it:07d}.png")
        assert png.shape[0] > png.shape[1] > 100  # 2 sequences x (real, generated) rows, 3 columns
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["counters"]["iteration"] == 4
    assert state["data"]["num_actions"] == 6 and state["config"]["world_model"]["model"]["generator_channels"][0] == 8
    for key, value in trainer.generator.state_dict().items():
        assert torch.equal(state["generator"][key], value), key


def test_resume_continues_the_iteration_count(trained, tmp_path, capsys):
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
    capsys.readouterr()
    assert main(["gdm", "train", "--run-dir", str(run), "--resume", "train.iterations=8",
                 "world_model.model.noise_dim=10"]) == 2
    assert "written by another config (world_model.model.noise_dim: checkpoint has 100, config has 10)" in \
        capsys.readouterr().err


# ----------------------------------------------------------------------- guard
def test_nan_loss_rolls_back_to_last_good_checkpoint(data, tmp_path, capsys):
    run = tmp_path / "run"
    trainer = GDMTrainer(gdm_train_cfg("train.iterations=5"), run, data["train"], data["test"])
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
    # A critic learning rate of 1e6 blows the (unconstrained) BatchNorm scales up at once in the paper's
    # form (a residual generator starts as copy-last and takes a step longer to be knocked off).
    args = ["gdm", "train", "--data", str(data["train"]), "--run-dir", str(run), *GDM_TRAIN_SMALL, "train.iterations=6",
            "world_model=pong_paper",
            "world_model.optim.critic.lr=1e6", "guard.max_rollbacks=2", "guard.max_abs_wasserstein=100"]
    assert main(args) == 1
    err = capsys.readouterr()
    assert "training diverged 3 times (guard.max_rollbacks = 2)" in err.err
    # It blows up in the first iteration, before any checkpoint: back to the initial weights.
    assert err.out.count("rolled back to the initial state (iteration 0)") == 3
    assert "|wasserstein|" in err.out or "is nan" in err.out or "is inf" in err.out
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["counters"]["rollbacks"] == 3
    # The checkpoint holds the last good state: here the initial weights (same seed, fresh build).
    fresh = GDMTrainer(load_config("gdm_pong", [*GDM_TRAIN_SMALL, "train.iterations=6", "world_model=pong_paper"]),
                       tmp_path / "fresh",
                       data["train"])
    for key, value in fresh.generator.state_dict().items():
        assert torch.equal(state["generator"][key], value), key
    with pytest.raises(GDMDivergenceError):
        GDMTrainer(load_config("gdm_pong", [*GDM_TRAIN_SMALL, "train.iterations=6", "world_model=pong_paper",
                                            "world_model.optim.critic.lr=1e6",
                                            "guard.max_rollbacks=0", "guard.max_abs_wasserstein=100"]),
                   tmp_path / "run2", data["train"]).train()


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
    assert "world_model.autocast = 'fp8' is not allowed: it must be one of null, 'bfloat16'" in capsys.readouterr().err


@slow_where_bf16_is_emulated
def test_bf16_autocast_training_runs_and_learns_like_fp32(data, tmp_path):
    """``world_model.autocast=bfloat16``: the step runs under autocast (bf16 activations), the
    checkpoint stays float32, and the training L2 falls as far as in float32."""
    l2 = {}
    for autocast in ("null", "bfloat16"):
        seen = l2.setdefault(autocast, [])
        # The paper's form: its L2 starts high and falls (a residual generator starts at copy-last's L2).
        trainer = GDMTrainer(gdm_train_cfg("world_model=pong_paper", "train.iterations=15",
                                           f"world_model.autocast={autocast}", "checkpoint.every_iterations=0",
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
    assert last16 < 1.1 * last32, l2  # measured: 1.0002
    for name in ("opt_generator", "opt_critic", "opt_reward_predictor"):  # optimiser state stays float32
        for slot in state[name]["state"].values():
            assert all(v.dtype == torch.float32 for k, v in slot.items() if k != "step" and v.is_floating_point())


def test_change_mask_either_on_the_pong_preset_names_the_key_to_clear():
    """The Pong preset sets ghost_weight 6; `change_mask=either` weighs ghost changes too, so
    the pair is refused with the key that fixes it, and with that key the `either` form builds."""
    from gats_rl.world_model.learner import WorldModelLearner

    wm = gdm_train_cfg("world_model.loss.change_mask=either")["world_model"]
    assert wm["loss"]["ghost_weight"] == 6
    with pytest.raises(ValueError, match=r"ghost_weight=6 weighs it too: add world_model.loss.ghost_weight=null"):
        WorldModelLearner(wm, 6)
    small = gdm_train_cfg("world_model.loss.change_mask=either", "world_model.loss.ghost_weight=null")["world_model"]
    loss = WorldModelLearner(small, 6).gdm_loss
    assert (loss.change_mask, loss.ghost_weight) == ("either", loss.change_weight)


@pytest.mark.parametrize("native", [False, True])
def test_bf16_autocast_warns_on_a_cpu_that_emulates_bf16(native, monkeypatch):
    """bf16 autocast on a CPU without AMX / AVX-512 BF16 is emulated (measured 18x slower than
    float32 on an AVX2 AMD EPYC): the learner says so and names the fix; with native bf16, or
    in float32, it is silent."""
    import warnings

    from gats_rl.world_model import learner

    monkeypatch.setattr(learner, "cpu_has_native_bf16", lambda: native)
    wm = gdm_train_cfg()["world_model"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        learner.WorldModelLearner({**wm, "autocast": "bfloat16"}, 6)
        learner.WorldModelLearner({**wm, "autocast": None}, 6)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    if native:
        assert not any("bfloat16" in m for m in messages), messages
    else:
        assert sum("world_model.autocast=null" in m for m in messages) == 1, messages


def test_guard_lr_factor_scales_the_rates_at_each_rollback_and_on_resume(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["gdm", "train", "--data", str(data["train"]), "--run-dir", str(run), *GDM_TRAIN_SMALL, "train.iterations=6",
            "world_model.optim.critic.lr=1e6", "guard.max_rollbacks=2", "guard.max_abs_wasserstein=100",
            "guard.lr_factor=0.5"]
    assert main(args) == 1
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["counters"]["lr_scale"] == 0.5**3
    resumed = GDMTrainer(load_config(run / "config.yaml", ["guard.max_rollbacks=5"]), run, resume=True)
    base = resumed.cfg["world_model"]["optim"]
    for opt, name in zip(resumed.learner.optimizers, ("generator", "critic", "reward_predictor")):
        assert opt.param_groups[0]["lr"] == pytest.approx(float(base[name]["lr"]) * 0.5**3), name


def test_rp_class_shares_give_the_reward_predictor_its_own_class_balanced_transitions():
    """``world_model.rp_class_shares``: the RP trains on transitions of its own, drawn with
    those shares of the reward classes (here only events), as many as the windows would
    give it; unset, it trains on the windows' transitions, which are mostly reward 0."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from gats_rl.world_model.learner import WorldModelLearner
    from tests.helpers import NA, collect

    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(600), batch_size=8)
    buffer.extend(collect(600, seed=0))
    rewards = buffer.storage[:]["next", "reward"].reshape(-1)
    assert 0 < int((rewards != 0).sum()) < 200
    wm = gdm_train_cfg()["world_model"]
    balanced = WorldModelLearner({**wm, "rp_class_shares": [0.5, 0.0, 0.5], "rp_prior_correction": False}, NA)
    seen = []
    forward = balanced.rp_loss.forward
    balanced.rp_loss.forward = lambda td: (seen.append(td["next", "reward"].clone()), forward(td))[1]
    assert balanced.update(buffer) is not None
    k = int(wm["loss"]["rollout_steps"])
    assert seen[0].shape == (int(wm["batch_size"]) * k, 1) and (seen[0] != 0).all()
    assert {-1.0, 1.0} <= set(seen[0].reshape(-1).tolist())
    # rp_prior_correction: the batch carries the resampling's log prior ratio
    corrected = WorldModelLearner({**wm, "rp_class_shares": [0.5, 0.0, 0.5], "rp_prior_correction": True}, NA)
    rp_batch = corrected.sample_rp(buffer)
    assert rp_batch["reward_logit_adjustment"].shape == (int(wm["batch_size"]) * k, 3)
    assert (rp_batch["reward_logit_adjustment"][:, [0, 2]] > 0).all()
    assert "reward_logit_adjustment" not in balanced.sample_rp(buffer).keys()
    plain = WorldModelLearner({**wm, "rp_class_shares": None}, NA)  # the paper's form
    assert plain.sample_rp(buffer) is None
    seen.clear()
    plain_forward = plain.rp_loss.forward
    plain.rp_loss.forward = lambda td: (seen.append(td["next", "reward"].clone()), plain_forward(td))[1]
    plain.update(buffer)
    assert (seen[0] == 0).float().mean() > 0.5  # the windows: mostly no event
    with pytest.raises(ValueError, match=r"3 non-negative numbers .*\[1.0, -1.0, 1.0\]"):
        WorldModelLearner({**wm, "rp_class_shares": [1.0, -1.0, 1.0]}, NA)


def test_a_run_that_fails_its_own_checks_leaves_no_run_folder(tmp_path):
    """The run folder is made by the first file a run writes: ``gdm train`` without data
    refuses before that, and leaves nothing behind (no empty folder to trip a later run)."""
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="no training data"):
        GDMTrainer(gdm_train_cfg(), run)
    assert not run.exists()


def test_channels_last_is_the_same_step_in_another_weight_layout():
    """``world_model.memory_format``: channels_last (the Pong preset's) stores every conv weight
    in oneDNN's layout; a step from the same weights on the same batch gives the same losses
    and weights as the contiguous layout, to float rounding."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from gats_rl.world_model.learner import WorldModelLearner
    from tests.helpers import NA, collect

    wm = gdm_train_cfg()["world_model"]
    assert wm["memory_format"] == "channels_last"
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(300), batch_size=8)
    buffer.extend(collect(300, seed=0))
    learners = {}
    for layout in ("contiguous", "channels_last"):
        torch.manual_seed(0)
        learners[layout] = WorldModelLearner({**wm, "memory_format": layout}, NA)
    a, b = learners["contiguous"], learners["channels_last"]
    convs = [p for p in b.generator.parameters() if p.dim() == 4]
    assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    assert not all(p.is_contiguous(memory_format=torch.channels_last) for p in a.generator.parameters() if p.dim() == 4)
    batch = a.sample(buffer, generator=torch.Generator().manual_seed(1))
    (gdm_a, rp_a, veto_a), (gdm_b, rp_b, veto_b) = a.step(batch.clone()), b.step(batch.clone())
    assert veto_a is None and veto_b is None
    for x, y in ((gdm_a, gdm_b), (rp_a, rp_b)):
        for key in ("loss_generator", "loss_critic", "loss_reward"):
            if key in x.keys():
                # (the critic's loss is a difference of two means of its outputs: absolute rounding)
                torch.testing.assert_close(y[key], x[key], rtol=1e-4, atol=1e-4)
    assert {"loss_generator", "loss_critic"} <= set(gdm_a.keys()) and "loss_reward" in rp_a.keys()
    # Adam's first step moves a weight by about lr whatever its gradient's size, so a gradient
    # near 0 whose rounding differs may move it the other way: 2 lr apart at most.
    lr = float(wm["optim"]["generator"]["lr"])
    for (name, pa), pb in zip(a.generator.named_parameters(), b.generator.parameters()):
        assert (pb - pa).abs().max() <= 2.5 * lr, name
    with pytest.raises(ValueError, match="memory_format"):
        WorldModelLearner({**wm, "memory_format": "nhwc"}, NA)
