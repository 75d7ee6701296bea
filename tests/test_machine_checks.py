"""Values this machine cannot honour are user errors (exit status 2, the key named) before a
run writes anything or allocates: a device it lacks, a logger whose package is missing,
a buffer or a study larger than its memory, a name no folder can carry; and a --resume of
a folder that holds no run."""

from __future__ import annotations

import importlib.util

import pytest

from gats_rl.cli import main

TINY = ["collector.total_frames=64", "collector.frames_per_batch=32", "logger.progress=false"]


@pytest.mark.parametrize("override,message", [
    ("device=banana", "device = 'banana' is not a device: use cpu, cuda, cuda:N or mps"),
    ("device=cuda:7", "device = 'cuda:7' does not exist on this machine"),
    ("logger.exp_name=" + "x" * 300, "logger.exp_name = 'xxx"),
    ("logger.exp_name=a/b", "without '/'"),
])
def test_a_value_the_machine_cannot_honour_exits_2_before_the_run_folder_exists(tmp_path, capsys, override, message):
    run = tmp_path / "run"
    assert main(["dqn", "--run-dir", str(run), override, *TINY]) == 2
    assert message in capsys.readouterr().err
    assert not run.exists()


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed here")
def test_a_logger_whose_package_is_missing_exits_2_before_anything_is_written(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["dqn", "--run-dir", str(run), "logger.backend=wandb", *TINY]) == 2
    assert "logger.backend = 'wandb' needs the package 'wandb', which is not installed" in capsys.readouterr().err
    assert not run.exists()


def test_a_replay_buffer_larger_than_memory_is_refused_before_it_is_allocated(tmp_path, capsys):
    assert main(["dqn", "--run-dir", str(tmp_path / "run"), "buffer.size=100000000000", *TINY]) == 2
    err = capsys.readouterr().err
    assert "buffer.size = 100000000000 needs about" in err and "GiB of memory" in err and "buffer.storage: memmap" in err


@pytest.mark.parametrize("override", ["study.steps=1000000000000", "study.seeds=100000000"])
def test_a_study_larger_than_memory_is_refused_before_anything_starts(tmp_path, capsys, override):
    out = tmp_path / "study"
    assert main(["goldfish", "--out", str(out), "study.agents=[dqn, gats-2]", override]) == 2
    assert "study.seeds x study.steps" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("command", ["dqn", "gats"])
def test_resume_of_a_folder_that_is_no_run_exits_2(tmp_path, capsys, command):
    assert main([command, "--resume", str(tmp_path / "nowhere")]) == 2
    assert "no config.yaml there; is it a run folder?" in capsys.readouterr().err


def test_a_network_too_large_for_memory_is_a_user_error(tmp_path, capsys):
    # (caught where torch's allocator refuses it: no estimate is made for network sizes)
    assert main(["dqn", "--run-dir", str(tmp_path / "run"), "network.num_cells=[100000000000]", *TINY]) == 2
    err = capsys.readouterr().err
    assert "out of memory: a setting asks torch to allocate" in err and "bytes" in err, err
