"""`gats-rl gdm eval` and `gdm rollouts` outputs."""

from __future__ import annotations

import json

import matplotlib.image
import pytest
import torch
from tensordict import TensorDict

from gats_rl.cli import main
from gats_rl.world_model import rollout_grid_size
from tests.helpers import (
    TEST_FRAMES,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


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


def test_rollouts_on_pong_start_from_a_state_that_shows_the_ball(trained, data, tmp_path):
    """Between points Pong has no ball; the grid's start state is one with the ball, for every seed."""
    from gats_rl.data import sample_sequences
    from gats_rl.data.frames import load_frame_buffer
    from gats_rl.envs.pong_objects import read_pong
    from gats_rl.world_model import plot_rollouts

    run, _, _ = trained
    buffer, _ = load_frame_buffer(data["test"])
    # Seeds whose first of the 64 seeded draws (the state a plain pick would take) shows no ball.
    ballless = [seed for seed in range(60) if not bool(read_pong(sample_sequences(
        buffer, 64, 1, generator=torch.Generator().manual_seed(seed))["pixels"][0, 0, -1])["ball_seen"])]
    assert ballless, "the test data should hold states between points"
    for seed in [0, *ballless[:2]]:
        info = plot_rollouts(run, data["test"], tmp_path / f"r{seed}.png", sequences=1, length=1, seed=seed)
        assert info["start_has_ball"] is True
        assert bool(read_pong(info["start_frame"])["ball_seen"]), seed


def test_eval_errors_equal_a_hand_computation_on_the_same_windows(trained, data, dqn_run, tmp_path):
    """eval.json's per-step L1/L2 (GDM and copy-last) and the GDM's Q deviation at step 1,
    recomputed here from the same seeded windows and noise."""
    from gats_rl.data.frames import load_frame_buffer
    from gats_rl.data.samplers import gdm_batch_from_sequences, sample_sequences
    from gats_rl.models import frames_from_gdm, frames_to_gdm, gdm_rollout
    from gats_rl.value.dqn import load_dqn_policy
    from gats_rl.world_model import load_world_model

    run, out, steps, n = trained[0], tmp_path / "eval", 4, 12
    assert main(["gdm", "eval", "--run-dir", str(run), "--data", str(data["test"]), "--dqn", str(dqn_run[0]),
                 "--steps", str(steps), "--sequences", str(n), "--out", str(out), "--seed", "3"]) == 0
    res = json.loads((out / "eval.json").read_text())
    gen, _, _, _ = load_world_model(run)
    buffer, _ = load_frame_buffer(data["test"])
    g = torch.Generator().manual_seed(3)
    seqs = sample_sequences(buffer, n, steps, generator=g)  # action_seq_len 1: no history
    batch = gdm_batch_from_sequences(seqs, history=0)
    frames = frames_to_gdm(batch["pixels_seq"])  # [n, 4 + steps, 84, 84] in [-1, 1]
    noise = torch.randn(n, steps, gen.noise_dim, generator=g)
    with torch.no_grad():
        fake = gdm_rollout(gen, frames[:, :4], batch["action_seq"], noise=noise)
    target, last = frames[:, 4:], frames[:, 3:4].expand(n, steps, 84, 84)
    for key, pred in (("l1", fake), ("copy_last_l1", last)):
        torch.testing.assert_close(torch.tensor(res[key]), (pred - target).abs().mean((0, 2, 3)), rtol=1e-4, atol=1e-6)
    for key, pred in (("l2", fake), ("copy_last_l2", last)):
        torch.testing.assert_close(torch.tensor(res[key]), (pred - target).pow(2).mean((0, 2, 3)), rtol=1e-4, atol=1e-7)
    q, _ = load_dqn_policy(dqn_run[0])
    real = batch["pixels_seq"]
    x = real[:, 1:5]  # the real stack after one step
    xh = torch.cat([real[:, 1:4], frames_from_gdm(fake[:, :1])], 1)  # its newest frame generated
    with torch.no_grad():
        qx = q(TensorDict({"pixels": x}, [n]))["action_value"]
        qh = q(TensorDict({"pixels": xh}, [n]))["action_value"]
    ratio = float((qh - qx).abs().mean() / qx.abs().mean())
    assert res["q_relative_deviation"]["gdm_ratio_of_means"][0] == pytest.approx(ratio, rel=1e-4)


def test_changed_pixel_metrics_equal_a_hand_computation_and_paths_are_relative(trained, data, tmp_path):
    """eval.json's errors on what moves (changed-pixel L1/L2, change recall and
    precision, GDM and copy-last), recomputed from the same windows; copy-last changes
    nothing at step 1, so its recall there is 0 and its changed-pixel error is the whole
    change. The file names its run and data relative to itself."""
    import os

    from gats_rl.data.frames import load_frame_buffer
    from gats_rl.data.samplers import gdm_batch_from_sequences, sample_sequences
    from gats_rl.models import frames_to_gdm, gdm_rollout
    from gats_rl.world_model import load_world_model

    run, out, steps, n, thr = trained[0], tmp_path / "eval", 3, 10, 0.05
    assert main(["gdm", "eval", "--run-dir", str(run), "--data", str(data["test"]), "--steps", str(steps),
                 "--sequences", str(n), "--out", str(out), "--seed", "4"]) == 0
    res = json.loads((out / "eval.json").read_text())
    gen, _, _, _ = load_world_model(run)
    buffer, _ = load_frame_buffer(data["test"])
    g = torch.Generator().manual_seed(4)
    batch = gdm_batch_from_sequences(sample_sequences(buffer, n, steps, generator=g), history=0)
    frames = frames_to_gdm(batch["pixels_seq"])
    noise = torch.randn(n, steps, gen.noise_dim, generator=g)
    with torch.no_grad():
        fake = gdm_rollout(gen, frames[:, :4], batch["action_seq"], noise=noise)
    target, prev = frames[:, 4:], frames[:, 3:3 + steps]
    last = frames[:, 3:4].expand_as(target)
    truly = (target - prev).abs() > thr
    ch = res["changed"]
    assert ch["threshold"] == thr and min(ch["pixels_per_frame"]) > 0  # the ball moves
    for name, pred in (("", fake), ("copy_last_", last)):
        moved = (pred - prev).abs() > thr
        for t in range(steps):
            m = truly[:, t]
            assert ch[f"{name}l1"][t] == pytest.approx(float((pred - target)[:, t].abs()[m].mean()), rel=1e-4)
            assert ch[f"{name}l2"][t] == pytest.approx(float((pred - target)[:, t].pow(2)[m].mean()), rel=1e-4)
            assert ch[f"{name}recall"][t] == pytest.approx(float((moved[:, t] & m).sum() / m.sum()), rel=1e-6)
            hits, made = float((moved[:, t] & m).sum()), float(moved[:, t].sum())
            assert ch[f"{name}precision"][t] == pytest.approx(hits / max(made, 1.0), rel=1e-6)
    assert ch["copy_last_recall"][0] == 0.0
    assert ch["copy_last_l1"][0] == pytest.approx(float((target - prev)[:, 0].abs()[truly[:, 0]].mean()), rel=1e-4)
    # Pong's ball and paddle, read from the frames: copy-last's errors by hand
    from gats_rl.envs.pong_objects import read_pong

    obj, truth, copy_ = res["pong_objects"], read_pong(target), read_pong(last)
    for t in range(steps):
        both = truth["ball_seen"][:, t] & copy_["ball_seen"][:, t]
        if int(both.sum()):
            err = (copy_["ball"][:, t] - truth["ball"][:, t]).norm(dim=-1)[both].median()
            assert obj["copy_last_ball_error_px"][t] == pytest.approx(float(err), rel=1e-5)
        assert obj["frames_with_ball"][t] == int(truth["ball_seen"][:, t].sum())
    assert len(obj["ball_drawn"]) == len(obj["paddle_error_px"]) == steps
    # paths relative to eval.json's folder
    assert not os.path.isabs(res["run_dir"]) and not os.path.isabs(res["data"])
    assert (out / res["run_dir"]).resolve() == run.resolve()
    assert (out / res["data"]).resolve() == data["test"].resolve()


@pytest.mark.parametrize("args,message", [
    (["--steps", "100000"], r"--steps 100000: .* has no \d+ consecutive steps without an episode end .*it holds 200 steps"),
    (["--sequences", "0"], "--sequences must be >= 1, got 0"),
    (["--steps", "0"], "--steps must be >= 1, got 0"),
])
def test_eval_outside_its_data_is_a_user_error(trained, data, tmp_path, capsys, args, message):
    import re

    assert main(["gdm", "eval", "--run-dir", str(trained[0]), "--data", str(data["test"]), "--out",
                 str(tmp_path / "eval"), *args]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "eval").exists()


def test_tree_error_cli_writes_the_table_and_json_without_paths(trained, dqn_run, tmp_path, capsys):
    run, out = trained[0], tmp_path / "tree"
    assert main(["gdm", "tree-error", "--run-dir", str(run), "--dqn", str(dqn_run[0]), "--states", "3",
                 "--depths", "1", "2", "--out", str(out)]) == 0
    text = (out / "tree_error.json").read_text()
    assert str(tmp_path) not in text and str(run) not in text
    res = json.loads(text)
    assert [r["depth"] for r in res["depths"]] == [1, 2] and res["states"] == 3
    assert res["q"].startswith("the greedy Q of")
    two = res["depths"][1]
    assert [lv["transitions"] for lv in two["levels"]] == [3 * 6, 3 * 36]  # (Pong's minimal set: 6 actions)
    assert 0 <= two["levels"][0]["exact_frames"] <= 1 and two["xi_abs_error"]["max"] >= two["xi_abs_error"]["mean"]
    assert "| 2 | 2 | 108 |" in (out / "tree_error.md").read_text()
    capsys.readouterr()
    assert main(["gdm", "tree-error", "--run-dir", str(run), "--depths", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--depths must be >= 1, got [0]" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_eval_reports_near_perfect_per_step_with_a_missing_ball_a_miss(trained, data, tmp_path):
    from gats_rl.world_model.evaluate import NEAR_PERFECT, near_perfect, near_perfect_table

    run, out = trained[0], tmp_path / "eval"
    assert main(["gdm", "eval", "--run-dir", str(run), "--data", str(data["test"]), "--steps", "3",
                 "--sequences", "24", "--out", str(out)]) == 0
    res = json.loads((out / "eval.json").read_text())
    obj, np_ = res["pong_objects"], res["near_perfect"]
    assert set(np_) == {*NEAR_PERFECT, "all"} and all(len(v) == 3 for v in np_.values())
    for t in range(3):
        if obj["ball_drawn"][t] is not None:  # (within 1 px needs the ball drawn: never above the drawn share)
            assert obj["ball_within_1px"][t] <= obj["ball_drawn"][t]
            assert np_["ball_drawn_0.95"][t] == (obj["ball_drawn"][t] >= 0.95)
        assert np_["l2_below_copy_last"][t] == (res["l2"][t] < res["copy_last_l2"][t])
        assert np_["change_precision_0.5"][t] == (res["changed"]["precision"][t] >= 0.5)
        verdicts = [np_[k][t] for k in NEAR_PERFECT]
        assert np_["all"][t] == (False if False in verdicts else None if None in verdicts else True)
    # The computer's paddle height (what difficulty 1 halves): copy-last keeps the last true height.
    assert len(obj["cpu_paddle_height_error"]) == 3 and 5 <= obj["true_cpu_paddle_height"][0] <= 7
    assert obj["copy_last_cpu_paddle_height_error"][0] <= 1.0
    # A barely trained GDM is not near-perfect: the whole-frame L1 target alone fails it.
    assert not all(np_["all"])
    # Targets that need Pong's objects are None on other data.
    other = {**res, "pong_objects": None}
    assert near_perfect(other)["ball_drawn_0.95"] == [None] * 3
    # eval.md: the numbers of eval.json per step, GDM against copy-last, and each target's verdict.
    md = (out / "eval.md").read_text().splitlines()
    row = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ")[1:] for line in md if line.startswith("| ")}
    assert row["whole-frame L2, GDM / copy-last"] == [f"{a:.5f} / {b:.5f}" for a, b in zip(res["l2"], res["copy_last_l2"])]
    assert row["ball drawn, GDM / copy-last"][0] == f"{obj['ball_drawn'][0]:.2f} / {obj['copy_last_ball_drawn'][0]:.2f}"
    assert row["target: whole-frame L1 below copy-last's"] == ["yes" if v else "no" for v in np_["l1_below_copy_last"]]
    assert row["**every target**"] == ["**no**" if not v else "**yes**" for v in np_["all"]]
    other_rows = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ")[1:]
                  for line in near_perfect_table(other).splitlines() if line.startswith("| ")}
    assert other_rows["target: the ball drawn in >= 95% of the frames that show one"] == ["—"] * 3
    assert other_rows["ball drawn, GDM / copy-last"] == ["— / —"] * 3
    # Unknown targets do not count as met: with the others met, "every target" is unknown.
    passing = {**other, "l1": [0.0] * 3, "l2": [0.0] * 3, "changed": {**other["changed"], "precision": [1.0] * 3}}
    assert near_perfect(passing)["all"] == [None] * 3


def test_rollouts_with_truth_put_the_true_frames_under_each_gdm_row(trained, data, tmp_path):
    from gats_rl.data.frames import load_frame_buffer
    from gats_rl.data.samplers import gdm_batch_from_sequences, sample_sequences
    from gats_rl.envs.pong_objects import read_pong
    from gats_rl.world_model import plot_rollouts

    run, png = trained[0], tmp_path / "truth.png"
    res = plot_rollouts(run, data["test"], png, sequences=3, length=4, seed=5, truth=True)
    h, w = matplotlib.image.imread(png).shape[:2]
    assert res["rows"] == 6 and (w, h) == rollout_grid_size(6, 4)
    assert res["frames"].shape == res["true_frames"].shape == (3, 4, 84, 84)
    # The true rows: the held-out windows' own frames (the first seeded windows whose start shows the ball).
    buffer, _ = load_frame_buffer(data["test"])
    batch = gdm_batch_from_sequences(sample_sequences(buffer, 64, 4, generator=torch.Generator().manual_seed(5)))
    seen = read_pong(batch["pixels_seq"][:, 3])["ball_seen"]
    idx = torch.cat([torch.arange(64)[seen], torch.arange(64)[~seen]])[:3]
    assert torch.equal(res["true_frames"], batch["pixels_seq"][idx, 4:8])
    assert res["actions"] == batch["action_seq"][idx, :4].tolist() and res["start_has_ball"] is True
    assert not torch.equal(res["frames"], res["true_frames"])


def test_an_exported_run_is_read_like_its_run_and_transfers_its_weights(trained, data, tmp_path, capsys):
    from gats_rl.checkpoint import load_checkpoint
    from gats_rl.world_model import load_world_model

    run, out = trained[0], tmp_path / "export"
    assert main(["gdm", "export", "--run-dir", str(run), "--out", str(out)]) == 0
    state = load_checkpoint(out / "checkpoint.pt")
    assert state["kind"] == "gdm_weights" and "critic" not in state and not any(k.startswith("opt") for k in state)
    assert "train" not in state["data"] and str(tmp_path.parent) not in (out / "config.yaml").read_text()
    gen_a, _, rp_a, _ = load_world_model(run)
    gen_b, _, rp_b, _ = load_world_model(out)
    for a, b in ((gen_a, gen_b), (rp_a, rp_b)):
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    # gdm eval reads it as it reads the run: the same numbers.
    for src, dst in ((run, tmp_path / "e1"), (out, tmp_path / "e2")):
        assert main(["gdm", "eval", "--run-dir", str(src), "--data", str(data["test"]), "--steps", "2",
                     "--sequences", "8", "--out", str(dst)]) == 0
    ea, eb = (json.loads((d / "eval.json").read_text()) for d in (tmp_path / "e1", tmp_path / "e2"))
    assert ea["l2"] == eb["l2"] and ea["reward_predictor"] == eb["reward_predictor"]
    capsys.readouterr()
    assert main(["gdm", "export", "--run-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "holds no GDM checkpoint.pt" in capsys.readouterr().err
