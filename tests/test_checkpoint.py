"""Atomic checkpoints and run states: damaged and malicious files, kills inside a save, resumed logs."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from gats_rl.checkpoint import (
    CheckpointError,
    atomic_save,
    clean_run_dir,
    load_checkpoint,
    save_run_state,
    truncate_scalar_logs,
)
from gats_rl.cli import main
from gats_rl.data.persist import load_buffer
from gats_rl.data.replay import make_replay_buffer


def test_atomic_save_leaves_old_file_on_failure(tmp_path):
    path = tmp_path / "ckpt.pt"
    atomic_save({"x": torch.ones(2)}, path)

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_save({"x": Unpicklable()}, path)
    assert torch.equal(load_checkpoint(path)["x"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp file left behind


class Payload:
    """Unpickling it creates the file ``marker``: proof that the pickle ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04truncated", bytes(range(256)) * 4, "truncated"])
def test_a_damaged_checkpoint_gives_a_clear_error(tmp_path, content):
    path = tmp_path / "checkpoint.pt"
    if content == "truncated":
        atomic_save({"x": torch.ones(1000)}, path)
        path.write_bytes(path.read_bytes()[:300])
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"checkpoint .*checkpoint.pt is damaged or not a gats_rl checkpoint"):
        load_checkpoint(path)


def test_a_malicious_checkpoint_is_refused_without_running_it(tmp_path, capsys):
    marker = tmp_path / "PWNED"
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"config": {}, "payload": Payload(marker)}, run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="damaged or not a gats_rl checkpoint.*weights_only=True, so nothing in it ran"):
        load_checkpoint(run / "checkpoint.pt")
    assert main(["gdm", "eval", "--run-dir", str(run), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "damaged or not a gats_rl checkpoint" in err and "Traceback" not in err
    assert not marker.exists()


def test_save_run_state_keeps_one_complete_version_and_cleans_leftovers(tmp_path):
    run = tmp_path / "run"
    for i in range(3):
        folders = save_run_state(run, {"i": i}, {"buffer": lambda d, i=i: (d.mkdir(), (d / "x.json").write_text(str(i)))})
    versions = list((run / "state").iterdir())
    assert len(versions) == 1 and (run / folders["buffer"] / "x.json").read_text() == "2"
    (run / "state" / "v0-killed").mkdir()
    (run / "checkpoint.pt.abc.tmp").write_bytes(b"half")
    clean_run_dir(run)
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "state"]
    assert [p.name for p in (run / "state").iterdir()] == [versions[0].name]


def test_a_save_is_on_disk_before_the_old_version_goes(tmp_path, monkeypatch):
    # Every file and folder of the new version, the checkpoint and the run folder's entry
    # for it are fsynced before the old version is removed (a power cut then keeps one
    # complete state, not a checkpoint naming unwritten files).
    import shutil

    import gats_rl.checkpoint as ckpt

    run = tmp_path / "run"
    save_run_state(run, {"i": 0}, {"buffer": lambda d: (d.mkdir(), (d / "x.json").write_text("0"))})
    old = next((run / "state").iterdir())
    events = []
    real_fsync, real_rmtree = os.fsync, shutil.rmtree
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))),
                                                 real_fsync(fd))[1])
    monkeypatch.setattr(ckpt.shutil, "rmtree", lambda p, **kw: (events.append(("rmtree", str(p))), real_rmtree(p, **kw))[1])

    def write(d):
        d.mkdir()
        (d / "a.memmap").write_bytes(b"1" * 8)
        (d / "sub").mkdir()
        (d / "sub" / "b.json").write_text("{}")

    folders = save_run_state(run, {"i": 1}, {"buffer": write})
    new = run / folders["buffer"]
    removed = events.index(("rmtree", str(old)))
    synced = {path for kind, path in events[:removed] if kind == "fsync"}
    for path in (new / "a.memmap", new / "sub" / "b.json", new / "sub", new, new.parent, run):
        assert str(path.resolve()) in synced, path
    # (the checkpoint is synced as its temporary file, before the rename that makes it checkpoint.pt)
    assert any(p.startswith(str((run / "checkpoint.pt.").resolve())) and p.endswith(".tmp") for p in synced)


def test_a_checkpoint_that_is_a_folder_is_named_as_one(tmp_path):
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(CheckpointError, match="is a folder, not a checkpoint file"):
        load_checkpoint(tmp_path / "ckpt")


def test_truncate_scalar_logs_drops_rows_past_the_step(tmp_path):
    log = tmp_path / "logs" / "scalars" / "train" / "loss.csv"
    log.parent.mkdir(parents=True)
    log.write_text("10,1.0\n20,2.0\n30,3.0\n")
    assert truncate_scalar_logs(tmp_path / "logs", 20) == 1
    assert log.read_text() == "10,1.0\n20,2.0\n"


def _scalars(run):
    out = {}
    for path in sorted((run / "logs").rglob("*.csv")):
        rows = [line.split(",") for line in path.read_text().splitlines()]
        out[str(path.relative_to(run))] = [(int(r[0]), r[1]) for r in rows]
    return out


KILL_RUN = ["collector.total_frames=3072", "collector.frames_per_batch=64", "collector.init_random_frames=256",
            "updates.learning_starts=256", "eval.every_frames=1024", "eval.episodes=2", "checkpoint.every_frames=1024",
            "checkpoint.save_buffer=true", "logger.progress=false", "env.num_envs=4", "exploration.annealing_frames=2048"]


def _cli(args, env=None):
    return subprocess.run([sys.executable, "-m", "gats_rl.cli", *args], capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}, timeout=300)


@pytest.fixture(scope="module")
def uninterrupted_kill_run(tmp_path_factory):
    """The uninterrupted run every kill case compares its logs with: the same in each
    case, so it runs once per module (a subprocess run costs ~10 s on 2 cores)."""
    whole = tmp_path_factory.mktemp("whole")
    out = _cli(["dqn", "--run-dir", str(whole), *KILL_RUN])
    assert out.returncode == 0, out.stderr[-2000:]
    return _scalars(whole)


@pytest.mark.parametrize("point", ["before_folder:buffer:2", "before_checkpoint:2", "checkpoint_written:2",
                                   "after_checkpoint:2"])
def test_a_kill_anywhere_in_save_leaves_one_consistent_state_that_resumes(tmp_path, point, uninterrupted_kill_run):
    """A real ``gats-rl dqn`` process killed at a point inside its 2nd checkpoint save:
    ``checkpoint.pt`` names a buffer holding exactly its frames, the run resumes to the
    end, and its logs hold every step once and equal an uninterrupted run's up to the checkpoint."""
    killed = tmp_path / "killed"
    out = _cli(["dqn", "--run-dir", str(killed), *KILL_RUN], {"GATS_RL_CRASH_AT": point})
    assert out.returncode == 86, out.stderr[-2000:]
    state = load_checkpoint(killed / "checkpoint.pt")
    frames = state["counters"]["frames"]
    assert frames == (2048 if point == "after_checkpoint:2" else 1024)
    buffer = make_replay_buffer(100_000, 64)
    load_buffer(buffer, killed / state["folders"]["buffer"])
    assert len(buffer) == frames
    out = _cli(["dqn", "--resume", str(killed), "logger.progress=false"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert not list(killed.glob("checkpoint.pt.*.tmp")) and len(list((killed / "state").iterdir())) == 1
    a, b = _scalars(killed), uninterrupted_kill_run
    assert a.keys() == b.keys()
    for name in a:
        steps = [s for s, _ in a[name]]
        assert steps == sorted(set(steps)), f"{name} logs a step twice"
        if not name.endswith("fps.csv"):  # wall-clock speed differs between runs
            assert [r for r in a[name] if r[0] <= frames] == [r for r in b[name] if r[0] <= frames], name
    assert load_checkpoint(killed / "checkpoint.pt")["counters"]["frames"] == 3072


def test_a_run_killed_before_its_first_checkpoint_resumes_from_zero_without_doubled_logs(tmp_path):
    run = tmp_path / "run"
    out = _cli(["dqn", "--run-dir", str(run), *KILL_RUN], {"GATS_RL_CRASH_AT": "before_checkpoint:1"})
    assert out.returncode == 86 and not (run / "checkpoint.pt").exists() and _scalars(run)
    out = _cli(["dqn", "--resume", str(run), "logger.progress=false"])
    assert out.returncode == 0, out.stderr[-2000:]
    for name, rows in _scalars(run).items():
        steps = [s for s, _ in rows]
        assert steps == sorted(set(steps)), f"{name} logs a step twice"
    assert not list((run / "state").iterdir()) or len(list((run / "state").iterdir())) == 1


def test_a_killed_gats_run_with_dyna_keeps_both_buffers_with_its_checkpoint(tmp_path):
    """GATS with Dyna-Q: the real and the generated buffer are saved with the checkpoint
    as one state; killed inside the 2nd save, it resumes with both as checkpointed."""
    run = tmp_path / "run"
    args = ["collector.total_frames=2048", "collector.frames_per_batch=64", "collector.init_random_frames=256",
            "updates.learning_starts=256", "eval.every_frames=0", "checkpoint.every_frames=512",
            "checkpoint.save_buffer=true", "logger.progress=false", "env.num_envs=4", "dyna.enabled=true",
            "env.goldfish.width=5", "env.goldfish.height=5", "env.goldfish.bucket=[4,0]"]
    out = _cli(["gats", "--run-dir", str(run), *args], {"GATS_RL_CRASH_AT": "before_checkpoint:2"})
    assert out.returncode == 86, out.stderr[-2000:]
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["counters"]["frames"] == 512 and set(state["folders"]) == {"buffer", "generated_buffer"}
    assert len(list((run / "state").iterdir())) == 2  # the checkpointed version and the killed save's
    real, generated = make_replay_buffer(100_000, 64), make_replay_buffer(100_000, 64)
    load_buffer(real, run / state["folders"]["buffer"])
    load_buffer(generated, run / state["folders"]["generated_buffer"])
    assert len(real) == 512 and len(generated) > 0
    out = _cli(["gats", "--resume", str(run), "logger.progress=false"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["frames"] == 2048
    assert len(list((run / "state").iterdir())) == 1


def test_a_killed_gdm_run_resumes_at_its_checkpoint_with_logs_cut_back(data, tmp_path):
    from tests.helpers import GDM_TRAIN_SMALL

    run = tmp_path / "gdm"
    args = ["gdm", "train", "--data", str(data["train"]), "--run-dir", str(run), *GDM_TRAIN_SMALL, "train.iterations=6"]
    out = _cli(args, {"GATS_RL_CRASH_AT": "checkpoint_written:2"})  # inside the save at iteration 4
    assert out.returncode == 86, out.stderr[-2000:]
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["iteration"] == 2
    assert max(s for s, _ in _scalars(run)["logs/scalars/train/l2.csv"]) == 4  # logged before the kill
    out = _cli(["gdm", "train", "--run-dir", str(run), "--resume", "logger.progress=false"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["iteration"] == 6
    assert not list(run.glob("checkpoint.pt.*.tmp"))
    for name, rows in _scalars(run).items():
        steps = [s for s, _ in rows]
        assert steps == sorted(set(steps)), f"{name} logs a step twice"


def test_crash_point_exits_on_the_nth_visit_of_its_label_only(monkeypatch):
    """In process, with ``os._exit`` replaced: the hook the kill tests drive."""
    import gats_rl.checkpoint as ck

    exits = []
    monkeypatch.setattr(ck.os, "_exit", lambda code: exits.append(code))
    monkeypatch.setattr(ck, "_CRASH_COUNTS", {})
    monkeypatch.delenv("GATS_RL_CRASH_AT", raising=False)
    ck.crash_point("save")
    assert exits == []
    monkeypatch.setenv("GATS_RL_CRASH_AT", "save:3")
    for _ in range(2):
        ck.crash_point("save")
        ck.crash_point("load")  # another label never counts
    assert exits == []
    ck.crash_point("save")
    assert exits == [86]
    monkeypatch.setenv("GATS_RL_CRASH_AT", "before_folder:buffer")  # a label with a colon, no count: the 1st
    ck.crash_point("before_folder")
    assert exits == [86]
    ck.crash_point("before_folder:buffer")
    assert exits == [86, 86]


def test_check_config_compatible_names_every_difference_outside_the_mutable_settings():
    from gats_rl.checkpoint import check_config_compatible

    saved = {"a": {"b": 1, "c": [1, 2]}, "lr": 0.1, "collector": {"total_frames": 10}}
    check_config_compatible(saved, {"a": {"b": 1, "c": [1, 2]}, "lr": 0.1, "collector": {"total_frames": 99}},
                            mutable=("collector.total_frames",))
    with pytest.raises(ValueError) as err:
        check_config_compatible(saved, {"a": {"b": 2, "c": [1, 2], "new": 0}, "lr": 0.1,
                                        "collector": {"total_frames": 10}}, mutable=("collector",))
    msg = str(err.value)
    assert "a.b: checkpoint has 1, config has 2" in msg and "a.new: checkpoint has '<missing>', config has 0" in msg
    assert "lr" not in msg and "start a new run directory" in msg
    # a mutable prefix covers its sub-keys but not a longer sibling name
    with pytest.raises(ValueError, match="collector_x"):
        check_config_compatible({"collector_x": 1}, {"collector_x": 2}, mutable=("collector",))
    # an added setting: its absence means the given value, on either side
    check_config_compatible({"a": {"b": 1}}, {"a": {"b": 1, "new": False}}, mutable=(), added={"a.new": False})
    check_config_compatible({"a": {"b": 1, "new": False}}, {"a": {"b": 1}}, mutable=(), added={"a.new": False})
    with pytest.raises(ValueError, match="a.new: checkpoint has False, config has True"):
        check_config_compatible({"a": {"b": 1}}, {"a": {"b": 1, "new": True}}, mutable=(), added={"a.new": False})


def test_state_folder_and_recover_dir(tmp_path):
    from gats_rl.checkpoint import CheckpointError, recover_dir, state_folder

    run = tmp_path / "run"
    (run / "state" / "v1" / "buffer").mkdir(parents=True)
    assert state_folder(run, {"folders": {"buffer": "state/v1/buffer"}}, "buffer") == run / "state" / "v1" / "buffer"
    assert state_folder(run, {"folders": {}}, "buffer") is None and state_folder(run, {}, "buffer") is None
    for bad in ("/etc", "state/../../x", "other/v1/buffer"):
        with pytest.raises(CheckpointError, match="not a version folder inside"):
            state_folder(run, {"folders": {"buffer": bad}}, "buffer")
    # recover_dir: a folder caught mid-swap (only "NAME.old" left) comes back; otherwise nothing moves
    (run / "buf.old").mkdir()
    assert recover_dir(run / "buf") == run / "buf" and (run / "buf").is_dir() and not (run / "buf.old").exists()
    (run / "buf.old").mkdir()
    recover_dir(run / "buf")
    assert (run / "buf.old").is_dir()  # both exist: the current one wins, the old one stays for clean-up


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_sigint_stops_a_run_with_a_checkpoint_and_a_resume_line(tmp_path):
    """SIGINT in the middle of a `gats-rl dqn` run: a checkpoint at the batch's end, one line
    naming the resume command, exit status 130, no traceback; the run then resumes from it."""
    import signal
    import time

    run = tmp_path / "run"
    args = [a for a in KILL_RUN if not a.startswith("collector.total_frames")] + ["collector.total_frames=10000000"]
    proc = subprocess.Popen([sys.executable, "-m", "gats_rl.cli", "dqn", "--run-dir", str(run), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and not list((run / "logs").rglob("*.csv")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    time.sleep(1.0)  # (training, past its first batches)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    line = [x for x in err.splitlines() if "interrupted at frame" in x]
    assert len(line) == 1 and line[0].endswith(f"checkpoint written; resume with: gats-rl dqn --resume {run}"), err
    frames = load_checkpoint(run / "checkpoint.pt")["counters"]["frames"]
    assert f"interrupted at frame {frames:,};" in line[0] and frames > 0
    # On from that checkpoint to a nearby end (the total may be extended or cut at a resume).
    res = _cli(["dqn", "--resume", str(run), f"collector.total_frames={frames + 128}"])
    assert res.returncode == 0, res.stderr[-2000:]
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["frames"] == frames + 128


@pytest.mark.parametrize("kind", ["oserror", "torch_writer"])
def test_a_full_disk_is_a_clear_error_and_the_last_checkpoint_stays_whole(tmp_path, monkeypatch, capsys, kind):
    import errno

    calls = []
    real_save = torch.save

    def save(obj, f, *args, **kwargs):  # the 2nd checkpoint's write runs out of space
        calls.append(1)
        if len(calls) == 2:
            if kind == "oserror":
                raise OSError(errno.ENOSPC, "No space left on device", str(getattr(f, "name", f)))
            raise RuntimeError("[enforce fail at inline_container.cc:626] . PytorchStreamWriter failed writing "
                               "file data/0: file write failed (No space left on device)")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    run = tmp_path / "run"
    args = [a for a in KILL_RUN if not a.startswith("checkpoint.save_buffer")] + ["checkpoint.save_buffer=false"]
    assert main(["dqn", "--run-dir", str(run), *args]) == 2
    err = capsys.readouterr().err
    assert "error: the disk is full" in err and "then resume the run" in err, err
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["frames"] == 1024  # the first checkpoint, whole
    assert not list(run.glob("*.tmp"))


def test_a_finished_run_resumed_rewrites_its_outputs_and_names_only_files_it_wrote(tmp_path, capsys):
    # Killed after its final save (or its outputs deleted): --resume writes them again.
    run = tmp_path / "run"
    short = [a for a in KILL_RUN if not a.startswith("collector.total_frames")] + ["collector.total_frames=1024"]
    assert main(["dqn", "--run-dir", str(run), *short]) == 0
    written = {name: (run / name).read_bytes() for name in ("episode_returns.csv", "eval_returns.csv")}
    for name in ("episode_returns.csv", "eval_returns.csv", "summary.json", "returns.png"):
        (run / name).unlink()
    capsys.readouterr()
    assert main(["dqn", "--resume", str(run)]) == 0
    out = capsys.readouterr().out
    assert f"returns plot: {run / 'returns.png'}" in out
    for name in ("summary.json", "returns.png"):
        assert (run / name).exists(), name
    assert {name: (run / name).read_bytes() for name in written} == written
