"""Nothing read from disk is unpickled: planted pickles in buffer, frames and run folders
are refused with a clear error, and their code never runs."""

from __future__ import annotations

import pickle
import shutil

import pytest
import torch
from tensordict import TensorDict

from gats_rl.cli import main
from gats_rl.data.frames import load_frame_buffer
from gats_rl.data.persist import UnsafeDataError, load_buffer, save_buffer
from gats_rl.data.replay import make_replay_buffer

pytestmark = pytest.mark.usefixtures("one_thread")


class Payload:
    """Unpickling it creates the file ``marker``: proof that the pickle ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _plant(path, marker):
    path.write_bytes(pickle.dumps(Payload(marker)))


def _small_buffer(tmp_path):
    rb = make_replay_buffer(64, 8, storage="memmap", scratch_dir=tmp_path / "scratch", pixel_key="pixels")
    px = torch.randint(0, 255, (20, 4, 84, 84), dtype=torch.uint8)
    rb.extend(TensorDict({"pixels": px, ("next", "pixels"): px, "action": torch.arange(20)}, [20]))
    return rb


def test_saved_buffer_round_trips_as_plain_data(tmp_path):
    rb = _small_buffer(tmp_path)
    save_buffer(rb, tmp_path / "dump")
    suffixes = {p.suffix for p in (tmp_path / "dump").rglob("*") if p.is_file()}
    assert suffixes == {".memmap", ".json"}  # TorchRL's prefetch.pkl is gone
    back = load_buffer(make_replay_buffer(64, 8, storage="memmap", scratch_dir=tmp_path / "s2", pixel_key="pixels"),
                       tmp_path / "dump")
    assert len(back) == 20 and torch.equal(back[torch.arange(20)]["pixels"], rb[torch.arange(20)]["pixels"])


@pytest.mark.parametrize("where", ["prefetch.pkl", "storage/other.pickle", "storage/next/pickle.pkl", "transform.t",
                                   "sampler/state.pt"])
def test_a_pickle_anywhere_in_a_buffer_folder_is_refused_unread(tmp_path, where):
    save_buffer(_small_buffer(tmp_path), tmp_path / "dump")
    target = tmp_path / "dump" / where
    target.parent.mkdir(parents=True, exist_ok=True)
    marker = tmp_path / "PWNED"
    _plant(target, marker)
    fresh = make_replay_buffer(64, 8, pixel_key="pixels")
    with pytest.raises(UnsafeDataError, match=rf"holds '{where}', and only memory-mapped tensors \(.memmap\) and JSON"):
        load_buffer(fresh, tmp_path / "dump")
    assert not marker.exists() and len(fresh) == 0


def test_a_symlink_in_a_buffer_folder_is_refused(tmp_path):
    save_buffer(_small_buffer(tmp_path), tmp_path / "dump")
    (tmp_path / "dump" / "storage" / "link.memmap").symlink_to(tmp_path / "scratch" / "action.memmap")
    with pytest.raises(UnsafeDataError, match="is a symbolic link"):
        load_buffer(make_replay_buffer(64, 8, pixel_key="pixels"), tmp_path / "dump")


@pytest.fixture
def shared_frames(data, tmp_path):
    """A copy of the collected Pong frames, as if someone had sent the folder, with a pickle planted in it."""
    folder = tmp_path / "frames"
    shutil.copytree(data["test"], folder)
    marker = tmp_path / "PWNED"
    _plant(folder / "buffer" / "prefetch.pkl", marker)
    return folder, marker


def test_a_shared_frames_folder_with_a_pickle_runs_nothing(shared_frames, trained, tmp_path, capsys):
    folder, marker = shared_frames
    with pytest.raises(UnsafeDataError, match="prefetch.pkl"):
        load_frame_buffer(folder)
    run = trained[0]
    commands = [
        ["gdm", "train", "--data", str(folder), "--run-dir", str(tmp_path / "r")],
        ["gdm", "eval", "--run-dir", str(run), "--data", str(folder), "--out", str(tmp_path / "e")],
        ["gdm", "rollouts", "--run-dir", str(run), "--data", str(folder), "--out", str(tmp_path / "x.png")],
    ]
    for args in commands:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert "refusing to read the frames in data folder" in err and "prefetch.pkl" in err, err
    assert not marker.exists()


def test_a_run_folder_with_a_planted_buffer_pickle_refuses_to_resume(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["dqn", "--run-dir", str(run), "collector.total_frames=512", "collector.init_random_frames=256",
            "updates.learning_starts=256", "eval.every_frames=0", "logger.progress=false", "checkpoint.save_buffer=true"]
    assert main(args) == 0
    folders = torch.load(run / "checkpoint.pt", weights_only=True)["folders"]
    marker = tmp_path / "PWNED"
    _plant(run / folders["buffer"] / "prefetch.pkl", marker)
    capsys.readouterr()
    assert main(["dqn", "--resume", str(run), "collector.total_frames=1024", "logger.progress=false"]) == 2
    assert "refusing to read the run's saved replay buffer" in capsys.readouterr().err
    assert not marker.exists()
