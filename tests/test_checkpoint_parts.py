"""tools/checkpoint_parts.py: a checkpoint split into parts under a size limit joins back to
the bit; a missing part or a tensor over the limit is refused, naming it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from gats_rl.checkpoint import atomic_save, load_checkpoint

_spec = importlib.util.spec_from_file_location("checkpoint_parts",
                                               Path(__file__).resolve().parents[1] / "tools" / "checkpoint_parts.py")
parts = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(parts)


def _state():
    torch.manual_seed(0)
    big = torch.randn(300, 1000)  # 1.2 MB
    return {"kind": "gdm_weights", "config": {"a": [1, 2], "b": None}, "counters": {"iteration": 3},
            "generator": {"w1": big, "w2": torch.randn(200, 1000), "b": torch.zeros(7, dtype=torch.int64)},
            "reward_predictor": {"w": torch.randn(100, 1000), "view": big[:10]}, "list": [torch.ones(2), "x"],
            "optimiser": {"state": {0: {"step": torch.tensor(3.0)}}, "param_groups": [{"betas": (0.5, 0.999)}]}}


def test_split_then_join_gives_the_checkpoint_back_to_the_bit(tmp_path):
    atomic_save(_state(), tmp_path / "ck.pt")
    files = parts.split(tmp_path / "ck.pt", 1.5, tmp_path / "out" / "gdm")
    assert len(files) >= 2 and all(f.stat().st_size < 1.6 * 2**20 for f in files)
    back = load_checkpoint(parts.join(tmp_path / "out" / "gdm", tmp_path / "joined.pt"))
    ref = _state()
    assert back["config"] == ref["config"] and back["counters"] == ref["counters"] and back["list"][1] == "x"
    for group in ("generator", "reward_predictor"):
        for k, v in ref[group].items():
            assert torch.equal(back[group][k], v) and back[group][k].dtype == v.dtype, (group, k)
    assert torch.equal(back["list"][0], torch.ones(2))
    assert back["optimiser"]["param_groups"][0]["betas"] == (0.5, 0.999)  # (a tuple, as torch.optim writes it)
    assert torch.equal(back["optimiser"]["state"][0]["step"], torch.tensor(3.0))


def test_a_second_split_replaces_the_first_one_s_parts(tmp_path):
    atomic_save(_state(), tmp_path / "ck.pt")
    first = parts.split(tmp_path / "ck.pt", 1.5, tmp_path / "gdm")
    second = parts.split(tmp_path / "ck.pt", 4.0, tmp_path / "gdm")
    assert len(second) < len(first) and sorted((tmp_path).glob("gdm.part-*")) == sorted(second)
    back = load_checkpoint(parts.join(tmp_path / "gdm", tmp_path / "j.pt"))
    assert torch.equal(back["generator"]["w2"], _state()["generator"]["w2"])


def test_two_tensors_on_one_path_are_refused(tmp_path):
    atomic_save({"a/b": torch.zeros(1), "a": {"b": torch.ones(1)}}, tmp_path / "ck.pt")
    with pytest.raises(ValueError, match="two tensors of the checkpoint have the path '/a/b'"):
        parts.split(tmp_path / "ck.pt", 1.0, tmp_path / "p")


def test_a_missing_part_and_a_tensor_over_the_limit_are_refused(tmp_path):
    atomic_save(_state(), tmp_path / "ck.pt")
    files = parts.split(tmp_path / "ck.pt", 1.5, tmp_path / "gdm")
    files[-1].unlink()
    with pytest.raises(ValueError, match="are not the .* parts of one checkpoint"):
        parts.join(tmp_path / "gdm", tmp_path / "j.pt")
    with pytest.raises(ValueError, match="generator/w1 alone is 1.1 MiB, over --max-mb 0.5"):
        parts.split(tmp_path / "ck.pt", 0.5, tmp_path / "small")


def test_git_keeps_the_parts_of_a_result_and_ignores_other_checkpoints():
    """The parts under docs/results are what a fresh checkout starts from (the source Pong GDM):
    a ``*.pt`` rule in .gitignore once kept them out of every commit, unnoticed."""
    import shutil
    import subprocess

    root = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")

    def ignored(path):
        return subprocess.run(["git", "check-ignore", "-q", path], cwd=root).returncode == 0

    assert not ignored("docs/results/gdm_pong_source/gdm_pong_source.part-1-of-2.pt")
    assert not ignored("docs/results/gdm_transfer/target_scratch/final.part-2-of-2.pt")
    assert ignored("docs/results/gdm_pong_source/checkpoint.pt")
    assert ignored("runs/source/checkpoint.pt")
