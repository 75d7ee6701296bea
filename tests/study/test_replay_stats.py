"""tools/goldfish_replay_stats.py against a brute force: a small study's memories read
back from its checkpoints, each stored (cell, action) decoded and stepped by the layout's
own transition."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from gats_rl.checkpoint import load_checkpoint
from gats_rl.config import load_config
from gats_rl.envs.factory import goldfish_layout
from gats_rl.study import run_study

_spec = importlib.util.spec_from_file_location(
    "goldfish_replay_stats", Path(__file__).resolve().parents[2] / "tools" / "goldfish_replay_stats.py")
stats_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stats_tool)


def test_memory_stats_equal_a_brute_force_over_the_stored_transitions(tmp_path):
    cfg = load_config("goldfish_study", ["study.agents=[dqn, gats-2]", "study.seeds=2", "study.steps=1500",
                                         "study.eval_every=500", "updates.learning_starts=500", "logger.progress=false",
                                         "study.workers=1"])
    run_study(cfg, tmp_path / "run")
    got = stats_tool.memory_stats(tmp_path / "run")
    assert [a["agent"] for a in got] == ["DQN", "GATS-2"]
    layout = goldfish_layout(cfg["env"]["goldfish"], float(cfg["loss"]["gamma"]))
    cells, A = layout.all_cells(), len(layout.action_order)
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "group-0.pt")
    rows, sizes = state["replay"]["rows"].long(), state["replay"]["size"].tolist()
    start = 0
    for m, n in enumerate(sizes):
        r = rows[start:start + n]
        start += n
        pos, act = cells[r // A], r % A
        nxt, _, term = layout.transition(pos, act)
        loops = ((nxt == pos).all(-1) & ~term).float().mean().item()
        top = torch.bincount(r // A, minlength=cells.shape[0]).max().item() / n
        seed = got[m // 2]["seeds"][m % 2]
        assert seed["stored"] == n == 1500  # (this memory keeps every step)
        assert seed["self_loop"] == pytest.approx(loops) and seed["top_cell"] == pytest.approx(top)
        assert seed["terminal"] == pytest.approx(term.float().mean().item())
        assert seed["cells"] == torch.unique(r // A).numel() and seed["e_q"] > 0
    assert "| GATS-2 |" in stats_tool.table(got)
