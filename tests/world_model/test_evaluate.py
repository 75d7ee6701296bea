"""`gats-rl gdm eval` and `gdm rollouts` outputs."""

from __future__ import annotations

import json

import matplotlib.image
import pytest
import torch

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
