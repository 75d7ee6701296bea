"""The Goldfish study resumes: from any group checkpoint to the uninterrupted run's result
bit for bit (engine and CLI), after a killed worker or a SIGINT; a finished study resumed
rewrites its outputs; another study's checkpoint, changed settings and a used folder are
refused before anything changes."""

from __future__ import annotations

import copy
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gats_rl.checkpoint import CheckpointError
from gats_rl.config import load_config
from gats_rl.study import run_study
from gats_rl.study.agents import parse_agents
from gats_rl.study.engines import run_agents
from gats_rl.study.runner import group_checkpoint

CLI = [sys.executable, "-c", "import sys; from gats_rl.cli import main; sys.exit(main())"]
# Small, but past learning_starts, with Dyna-Q's pending rows, eval snapshots and a target sync.
SMALL = ["study.agents=[dqn, gats-2, gats-1+dyna]", "study.seeds=2", "study.steps=4000", "study.eval_every=1000",
         "study.checkpoint_every=1000", "updates.learning_starts=500", "updates.target_update_steps=1500",
         "logger.progress=false"]


def _same_results(a: list[dict], b: list[dict]) -> None:
    for ra, rb in zip(a, b, strict=True):
        assert ra["agent"] == rb["agent"]
        for key in ra["params"].keys(True, True):
            assert torch.equal(ra["params"].get(key), rb["params"].get(key)), (ra["agent"], key)
        assert ra["episodes"] == rb["episodes"], ra["agent"]
        assert ra["errors"] == rb["errors"], ra["agent"]
        assert ra["last_move_explored"] == rb["last_move_explored"]
        assert [s for s, _, _ in ra["snapshots"]] == [s for s, _, _ in rb["snapshots"]]
        for (_, pa, va), (_, pb, vb) in zip(ra["snapshots"], rb["snapshots"]):
            assert torch.equal(va, vb)
            assert all(torch.equal(pa.get(k), pb.get(k)) for k in pa.keys(True, True))


@pytest.mark.parametrize("preset,extra", [("goldfish_study", ["study.form.tie_break=random"]),
                                          ("goldfish_study_notebook", [])])
def test_every_checkpoint_resumes_to_the_uninterrupted_run_bit_for_bit(preset, extra):
    cfg = load_config(preset, SMALL + extra)
    agents, seeds = parse_agents(["dqn", "gats-2", "gats-1+dyna", "uct-8-d3"]), [0, 1]
    states = []
    ref = run_agents(agents, cfg, seeds, progress=False, checkpoint=lambda s: states.append(copy.deepcopy(s)))
    assert [s["step"] for s in states] == [1000, 2000, 3000, 4000]
    assert [s["finished"] for s in states] == [False, False, False, True]
    for state in states:
        buf = io.BytesIO()  # through torch.save / weights_only load, as from disk
        torch.save(state, buf)
        buf.seek(0)
        _same_results(ref, run_agents(agents, cfg, seeds, progress=False, resume=torch.load(buf, weights_only=True)))


def test_a_checkpoint_of_other_members_is_refused():
    cfg = load_config("goldfish_study", SMALL)
    states = []
    run_agents(parse_agents(["dqn", "gats-2"]), cfg, [0, 1], progress=False, checkpoint=states.append)
    with pytest.raises(ValueError, match="members|parameters"):
        run_agents(parse_agents(["dqn"]), cfg, [0, 1], progress=False, resume=states[0])
    with pytest.raises(ValueError, match="tree engine writes no checkpoints"):
        run_agents(parse_agents(["dqn", "gats-2"]), cfg, [0, 1], progress=False, resume=states[0], engine="tree")


def _without_wall(x):
    if isinstance(x, dict):
        return {k: _without_wall(v) for k, v in x.items() if k != "wall_s"}
    if isinstance(x, list):
        return [_without_wall(v) for v in x]
    return x


def _same_outputs(a: Path, b: Path) -> None:
    """Two study folders hold the same results: every episode, every error, the summary but
    its wall times, and the snapshots' weights."""
    for name in ("returns.csv", "errors.csv"):
        assert (a / name).read_text() == (b / name).read_text(), name

    def table(p):  # (its last column is the wall time)
        return [line.rsplit("|", 2)[0] if line.startswith("|") else line for line in (p / "table.md").read_text().splitlines()]

    assert table(a) == table(b)
    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (a, b))
    assert _without_wall(sa) == _without_wall(sb)
    ta, tb = (torch.load(p / "snapshots.pt", weights_only=True) for p in (a, b))
    assert ta.keys() == tb.keys()
    for agent in ta:
        assert ta[agent].keys() == tb[agent].keys()
        assert all(torch.equal(ta[agent][k], tb[agent][k]) for k in ta[agent])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The reference: the small study, two worker processes, never interrupted."""
    out = tmp_path_factory.mktemp("ref") / "run"
    run_study(load_config("goldfish_study", [*SMALL, "study.workers=2"]), out)
    return out


def _cli(*args, env=None, **kwargs):
    return subprocess.run([*CLI, "goldfish", *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}, **kwargs)


def test_a_study_killed_after_a_checkpoint_resumes_to_the_uninterrupted_result(tmp_path, uninterrupted):
    run = tmp_path / "run"
    # A worker dies (os._exit, as a SIGKILL) right after its second checkpoint.
    killed = _cli("--preset", "goldfish_study", "--out", str(run), *SMALL, "study.workers=2", env={"GATS_RL_CRASH_AT": "study_group_saved:2"})
    assert killed.returncode != 0 and "died" in killed.stderr, killed.stderr[-2000:]
    assert not (run / "summary.json").exists()
    # A new run into the used folder is refused, the folder untouched.
    before = sorted(p.name for p in run.iterdir())
    again = _cli("--preset", "goldfish_study", "--out", str(run), *SMALL, "study.workers=2")
    assert again.returncode == 2 and "already holds a checkpoint; resume it" in again.stderr, again.stderr
    assert sorted(p.name for p in run.iterdir()) == before
    resumed = _cli("--resume", str(run))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed at step 2,000" in resumed.stdout
    _same_outputs(run, uninterrupted)


def test_a_one_process_study_killed_after_a_checkpoint_resumes(tmp_path):
    # study.workers=1: all agents in one batch in the config's order, which is not the order
    # the study's groups are sorted in (a Dyna-Q agent first): the checkpoint must still match.
    args = [*SMALL, "study.workers=1", "study.steps=3000"]
    ref = tmp_path / "ref"
    run_study(load_config("goldfish_study", args), ref)
    run = tmp_path / "run"
    killed = _cli("--preset", "goldfish_study", "--out", str(run), *args, env={"GATS_RL_CRASH_AT": "study_group_saved:2"})
    assert killed.returncode != 0 and not (run / "summary.json").exists()
    assert group_checkpoint(run, 0).exists() and not group_checkpoint(run, 1).exists()
    resumed = _cli("--resume", str(run))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "dqn, gats-2, gats-1+dyna: resumed at step 2,000" in resumed.stdout.lower()
    _same_outputs(run, ref)


@pytest.mark.slow  # (~40 s; SIGINT's checkpoint and exit 130 are also tested on gats-rl dqn in the default run)
@pytest.mark.skipif(not hasattr(signal, "SIGINT") or os.name != "posix", reason="POSIX signals")
def test_sigint_writes_checkpoints_exits_130_and_the_study_resumes(tmp_path, uninterrupted):
    run = tmp_path / "run"
    # Checkpoints every 1000 steps and a slower study: SIGINT comes while it trains.
    args = [*SMALL, "study.workers=2"]
    proc = subprocess.Popen([*CLI, "goldfish", "--preset", "goldfish_study", "--out", str(run), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and not group_checkpoint(run, 0).exists():
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    if proc.returncode == 0:  # (it finished before the signal came: nothing to test here)
        pytest.skip("the study ended before SIGINT")
    assert proc.returncode == 130, err[-2000:]
    assert f"resume with: gats-rl goldfish --resume {run}" in err
    assert "Traceback" not in err
    assert group_checkpoint(run, 0).exists() and group_checkpoint(run, 1).exists()
    resumed = _cli("--resume", str(run))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _same_outputs(run, uninterrupted)


def test_a_finished_study_resumed_rewrites_its_outputs_from_its_checkpoints(tmp_path, uninterrupted, capsys):
    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    for name in ("summary.json", "returns.csv", "snapshots.pt", "returns.png"):
        (run / name).unlink()
    run_study(load_config(run / "config.yaml"), run, resume=True)  # (no worker starts: both groups are done)
    assert capsys.readouterr().out.count(": finished") == 2
    assert (run / "returns.png").exists()
    _same_outputs(run, uninterrupted)


def _stamps(run: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.name != ".lock"}


def test_resume_refuses_changed_settings_and_another_study_s_checkpoint_before_anything_changes(tmp_path, uninterrupted):
    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    stamp = _stamps(run)
    with pytest.raises(ValueError, match="exploration.eps: checkpoint has 0.1, config has 0.2"):
        run_study(load_config(run / "config.yaml", ["exploration.eps=0.2"]), run, resume=True)
    # Group 0's checkpoint swapped for group 1's: refused, naming both agent sets.
    shutil.copy(group_checkpoint(run, 1), group_checkpoint(run, 0))
    stamp = _stamps(run)
    with pytest.raises(CheckpointError, match="holds agents"):
        run_study(load_config(run / "config.yaml"), run, resume=True)
    assert _stamps(run) == stamp
    # The CLI: --resume takes the run's own settings, and needs a study's folder.
    res = _cli("--resume", str(run), "--steps", "10")
    assert res.returncode == 2 and "drop --steps" in res.stderr, res.stderr
    res = _cli("--resume", str(tmp_path / "nowhere"))
    assert res.returncode == 2 and "no config.yaml there" in res.stderr, res.stderr
