"""A run touches only what it wrote, inside its own folder: a run folder with a part that
links elsewhere, or a checkpoint that names odd state folders, is refused before anything
is removed or cut back, and the link's target is left byte for byte as it was."""

from __future__ import annotations

import os

import pytest
import torch

from gats_rl.checkpoint import CheckpointError, rng_state
from gats_rl.trainers.run import RunFolder

CFG = {"seed": 0}


def _run_with_state(path):
    """A run folder as a killed run leaves it: a checkpoint naming its state version, and logs."""
    run = RunFolder(path, CFG)
    run.write_config()
    run.save({"config": CFG, "rng": rng_state(), "step": 10},
             {"buffer": lambda d: (d.mkdir(parents=True), (d / "rows.memmap").write_bytes(b"\1" * 64))})
    (path / "logs").mkdir()
    (path / "logs" / "r.csv").write_text("5,0.5\n20,0.25\n")
    return torch.load(path / "checkpoint.pt", weights_only=True)["folders"]["buffer"]


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("part", ["logs", "state"])
def test_a_run_folder_whose_part_links_elsewhere_is_refused_and_the_target_untouched(tmp_path, part):
    run = tmp_path / "run"
    _run_with_state(run)
    # The part moved elsewhere and linked back, with more in it than the checkpoint names:
    # rows past the checkpoint's step (a resume cuts those), a version it does not name
    # (a resume removes those).
    outside = tmp_path / "elsewhere"
    os.replace(run / part, outside)
    if part == "state":
        (outside / "vOTHER").mkdir()
        (outside / "vOTHER" / "x").write_bytes(b"keep me")
    else:
        (outside / "r2.csv").write_text("1,1\n99,2\n")
    os.symlink(outside, run / part)
    before = _snapshot(outside)
    with pytest.raises(CheckpointError, match=rf"{part} is a symbolic link .*must lie inside it"):
        RunFolder(run, CFG, resume=True)
    assert _snapshot(outside) == before


def test_a_linked_file_inside_the_logs_is_refused_too(tmp_path):
    run = tmp_path / "run"
    _run_with_state(run)
    outside = tmp_path / "mine.csv"
    outside.write_text("1,1\n99,2\n")
    os.symlink(outside, run / "logs" / "linked.csv")
    with pytest.raises(CheckpointError, match="linked.csv is a symbolic link"):
        RunFolder(run, CFG, resume=True)
    assert outside.read_text() == "1,1\n99,2\n"


@pytest.mark.parametrize("name", ["state/vBOGUS/buffer", "state/../../elsewhere", "/tmp/x", "state", "state/v1/a/b"])
def test_a_checkpoint_naming_odd_state_folders_is_refused_before_any_cleanup(tmp_path, name):
    run = tmp_path / "run"
    real = _run_with_state(run)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["folders"] = {"buffer": name}
    torch.save(state, run / "checkpoint.pt")
    before = _snapshot(run / "state")
    with pytest.raises(CheckpointError, match="buffer"):
        RunFolder(run, CFG, resume=True)
    assert _snapshot(run / "state") == before  # the real version is still there
    assert (run / real / "rows.memmap").read_bytes() == b"\1" * 64
