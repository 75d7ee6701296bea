"""tools/goldfish_initial_q.py: each seed's initial Q, rebuilt as the study builds it, against
a plain network made under the same seed; the offset key shifts it; the rank correlation
against a brute force."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
import yaml
from torch import nn

from gats_rl.config import load_config
from gats_rl.envs.factory import goldfish_layout

_spec = importlib.util.spec_from_file_location(
    "goldfish_initial_q", Path(__file__).resolve().parents[2] / "tools" / "goldfish_initial_q.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)


def _run(tmp_path, name, overrides):
    cfg = load_config("goldfish_study", ["study.agents=[dqn, gats-2]", "study.seeds=3", "seed=4", *overrides])
    run = tmp_path / name
    run.mkdir()
    (run / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    return run, cfg


def test_the_initial_q_is_the_seeds_plain_network_and_the_offset_shifts_it(tmp_path):
    run, cfg = _run(tmp_path, "plain", [])
    shifted, _ = _run(tmp_path, "shifted", ["study.init_q_offset=-1.5"])
    got, moved = tool.initial_q(run), tool.initial_q(shifted)
    assert sorted(got) == [4, 5, 6]
    layout = goldfish_layout(cfg["env"]["goldfish"], 0.99)
    cells = layout.live_cells()
    v_star = layout.q_star(0.99)[cells[:, 0], cells[:, 1]].amax(-1).double()
    for seed in (4, 5, 6):
        torch.manual_seed(seed)
        net = nn.Sequential(nn.Linear(2, 50), nn.ReLU(), nn.Linear(50, 4))
        with torch.no_grad():
            q = net(cells.float()).double()  # (observation: raw, the integer (x, y) as floats)
        assert got[seed]["optimism"] == pytest.approx(float((q.amax(-1) - v_star).mean()), abs=1e-6)
        assert got[seed]["greedy"] == torch.bincount(q.argmax(-1), minlength=4).tolist()
        assert moved[seed]["optimism"] == pytest.approx(got[seed]["optimism"] - 1.5, abs=1e-5)


def test_spearman_against_a_brute_force_over_rank_pairs():
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(7, generator=g).tolist(), torch.rand(7, generator=g).tolist()
    ra = [sorted(a).index(x) for x in a]
    rb = [sorted(b).index(x) for x in b]
    n = len(a)
    brute = 1 - 6 * sum((x - y) ** 2 for x, y in zip(ra, rb)) / (n * (n * n - 1))  # (no ties)
    assert tool.spearman(a, b) == pytest.approx(brute)
    assert tool.spearman(a, a) == pytest.approx(1.0) and tool.spearman(a, [-x for x in a]) == pytest.approx(-1.0)


def test_a_step_the_errors_do_not_hold_is_refused(tmp_path):
    run, _ = _run(tmp_path, "run", [])
    (run / "errors.csv").write_text("agent,seed,step,e_q,planner_error,bound\nDQN,4,10000,1.0,1.0,1.0\n")
    assert tool.e_q_at(run, 10000) == {("DQN", 4): 1.0}
    with pytest.raises(ValueError, match="no row at step 20000"):
        tool.e_q_at(run, 20000)


def test_two_runs_of_one_seed_are_refused(tmp_path):
    a, _ = _run(tmp_path, "a", [])
    b, _ = _run(tmp_path, "b", ["study.init_q_offset=1.0"])
    for run in (a, b):
        (run / "errors.csv").write_text("agent,seed,step,e_q,planner_error,bound\nDQN,4,10,1.0,1.0,1.0\n")
    with pytest.raises(ValueError, match=r"seeds \[4, 5, 6\] are in an earlier run too"):
        tool.main([str(a), str(b), "--step", "10"])
