"""One run per folder: a second process on a busy run folder refuses; a killed run leaves no stale lock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from gats_rl.trainers.run import RunFolder, RunFolderBusy

fcntl = pytest.importorskip("fcntl")

HOLDER = r"""
import sys, time
from gats_rl.trainers.run import RunFolder
RunFolder(sys.argv[1], {"seed": 0}).write_config()
print("holding", flush=True)
time.sleep(600)
"""


def _hold(path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "holding"
    return proc


def test_a_second_process_on_a_busy_run_folder_refuses_naming_the_holder(tmp_path):
    run = tmp_path / "run"
    holder = _hold(run)
    try:
        before = (run / "config.yaml").read_text()
        with pytest.raises(RunFolderBusy, match=rf"is in use by another run \(pid {holder.pid}\)"):
            RunFolder(run, {"seed": 1}).write_config()
        with pytest.raises(RunFolderBusy):  # (a resume too, before it cleans or cuts anything)
            RunFolder(run, {"seed": 1}, resume=True)
        assert (run / "config.yaml").read_text() == before  # nothing of the holder's was touched
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # The kernel drops the lock with the killed process: no stale lock (the used folder is
    # resumed: a new run refuses it).
    with pytest.raises(FileExistsError, match="is a used run folder"):
        RunFolder(run, {"seed": 2})
    RunFolder(run, {"seed": 2}, resume=True).write_config()
    assert "seed: 2" in (run / "config.yaml").read_text()
    assert (run / ".lock").read_text().strip() == str(os.getpid())


def test_a_new_run_refuses_a_used_folder_and_leaves_it_as_it_was(tmp_path):
    # A run killed before its first checkpoint: a config and logs, no checkpoint.pt.
    run = tmp_path / "run"
    RunFolder(run, {"seed": 0}).write_config()
    (run / "logs").mkdir()
    (run / "logs" / "reward.csv").write_text("1,0.5\n2,0.25\n")
    before = {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    with pytest.raises(FileExistsError, match=r"is a used run folder \(it holds config.yaml, logs\): resume"):
        RunFolder(run, {"seed": 1})
    assert {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"} == before
    RunFolder(tmp_path / "empty", {"seed": 1}).write_config()  # (an empty folder is not a used one)
    (tmp_path / "empty2").mkdir()
    RunFolder(tmp_path / "empty2", {"seed": 1}).write_config()


def test_the_same_process_keeps_its_lock_across_run_folders_of_one_path(tmp_path):
    first = RunFolder(tmp_path / "run", {"seed": 0})
    first.write_config()
    RunFolder(tmp_path / "run", {"seed": 0}, resume=True).write_config()  # (a run resumed in-process)


def test_a_second_study_on_a_busy_folder_exits_2_and_leaves_the_first_alone(tmp_path):
    cli = [sys.executable, "-c", "import sys; from gats_rl.cli import main; sys.exit(main())", "goldfish",
           "--out", str(tmp_path / "study"), "study.agents=[dqn]", "study.seeds=1", "study.eval_every=0",
           "study.workers=1", "logger.progress=false"]
    first = subprocess.Popen([*cli, "study.steps=3000000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (tmp_path / "study" / "config.yaml").exists():
            assert time.time() < deadline and first.poll() is None, first.communicate()
            time.sleep(0.3)
        second = subprocess.run([*cli, "study.steps=1000"], capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert f"is in use by another run (pid {first.pid})" in second.stderr
        assert first.poll() is None  # still running
        assert "3000000" in (tmp_path / "study" / "config.yaml").read_text()
    finally:
        first.kill()
        first.wait()


def test_a_forked_child_that_outlives_the_run_does_not_keep_its_folder_locked(tmp_path):
    # (a collector's forked worker that lingers after its run was killed)
    code = r"""
import multiprocessing as mp, sys, time
from gats_rl.trainers.run import RunFolder
RunFolder(sys.argv[1], {"seed": 0}).write_config()
child = mp.get_context("fork").Process(target=time.sleep, args=(600,))
child.start()
print(child.pid, flush=True)
time.sleep(600)
"""
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "run")], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    try:
        proc.kill()  # the run dies; its forked child lives on
        proc.wait()
        os.kill(child, 0)  # (still alive)
        RunFolder(tmp_path / "run", {"seed": 1}, resume=True).write_config()
    finally:
        os.kill(child, signal.SIGKILL)
