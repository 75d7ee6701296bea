"""The Goldfish study's processes: bad settings refused before anything starts, a dead
worker ends the study with a clear error, and no worker outlives the study."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gats_rl.config import load_config
from gats_rl.study import run_study

CLI = [sys.executable, "-c", "import sys; from gats_rl.cli import main; sys.exit(main())"]


def _workers(pid: int) -> list[int]:
    """The study's spawned workers among ``pid``'s children (not multiprocessing's resource tracker)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        for child in (task / "children").read_text().split():
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
            if b"multiprocessing" in cmd and b"resource_tracker" not in cmd:
                out.append(int(child))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")  # (a zombie has exited; nothing reaped it yet)


def _start_study(tmp_path) -> tuple[subprocess.Popen, list[int]]:
    proc = subprocess.Popen([*CLI, "goldfish", "--out", str(tmp_path / "run"), "study.agents=[dqn, gats-1]",
                             "study.seeds=1", "study.steps=5000000", "study.eval_every=0", "study.workers=2",
                             "logger.progress=false"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.5)
        workers = _workers(proc.pid)
    assert len(workers) == 2, "the study's 2 workers did not start"
    time.sleep(0.5)  # (still importing, or training: either way they must go with the study)
    return proc, workers


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads the process tree from /proc (Linux)")
def test_a_killed_worker_ends_the_study_at_once_with_a_clear_error_and_stops_the_other(tmp_path):
    proc, workers = _start_study(tmp_path)
    os.kill(workers[0], signal.SIGKILL)
    t0 = time.time()
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert time.time() - t0 < 15
    assert proc.returncode != 0
    assert "worker for" in err and "died (exit code -9" in err and "other groups were stopped" in err, err[-2000:]
    deadline = time.time() + 10
    while time.time() < deadline and _alive(workers[1]):
        time.sleep(0.2)
    assert not _alive(workers[1])


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads the process tree from /proc (Linux)")
def test_no_worker_outlives_a_killed_study(tmp_path):
    proc, workers = _start_study(tmp_path)
    proc.kill()  # SIGKILL: no handler, no cleanup in the main process
    proc.wait(timeout=10)
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    alive = [w for w in workers if _alive(w)]
    for w in alive:  # (do not leave them running if the test fails)
        os.kill(w, signal.SIGKILL)
    assert not alive, "workers outlived the study by more than 5 s"


@pytest.mark.parametrize("override, message", [
    ("env.goldfish.bucket=[20,0]", "bucket"),
    ("study.form.replay=notebook", "needs buffer.size: all, got 300"),
    ("dyna.strategy=geometric", "needs study.engine: tree"),
])
def test_bad_study_settings_are_refused_before_any_file_is_written(tmp_path, override, message):
    extra = ["buffer.size=300"] if "replay" in override else []
    cfg = load_config("goldfish_study_quick", [override, *extra, "study.steps=100"])
    with pytest.raises(ValueError, match=message):
        run_study(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
