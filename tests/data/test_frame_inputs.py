"""Inputs are never modified: a data folder whose memmaps disagree with their metadata (a
truncated file, an edited dtype or shape, actions past the folder's action count) is a
clear error before anything maps it, and every file is left byte for byte as it was; a
sound folder read and sampled is left as it was too."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest

from gats_rl.data.frames import collect_frames, load_frame_buffer


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames") / "pong"
    collect_frames("Pong", 30, root, seed=1, atari={"max_episode_frames": 400}, progress=False)
    return root


def _digest(folder):
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _edit_meta(path, key, field, value):
    meta = json.loads(path.read_text())
    meta[key][field] = value
    path.write_text(json.dumps(meta))


def _truncate(d):
    with open(d / "buffer/storage/pixels.memmap", "r+b") as f:
        f.truncate(400_000)


def _dtype(d):
    _edit_meta(d / "buffer/storage/meta.json", "pixels", "dtype", "torch.float64")  # (11 MB -> 90 MB in the issue)


def _shape(d):
    _edit_meta(d / "buffer/storage/next/meta.json", "pixels_newest", "shape", [30, 84, 85])


def _num_actions(d):
    meta = json.loads((d / "metadata.json").read_text())
    meta["num_actions"] = 2  # (the random policy played all 6 of Pong's)
    (d / "metadata.json").write_text(json.dumps(meta))


def _frames_count(d):
    meta = json.loads((d / "metadata.json").read_text())
    meta["frames"] = 60
    (d / "metadata.json").write_text(json.dumps(meta))


def _missing(d):
    (d / "buffer/storage/index.memmap").unlink()


@pytest.mark.parametrize("edit,message", [
    (_truncate, r"pixels.memmap is 400,000 bytes, but .*meta.json says 'pixels' is torch.uint8 of shape "
                r"\[30, 4, 84, 84\] \(846,720 bytes\); the file was left as it is"),
    (_dtype, r"says 'pixels' is torch.float64; it must be torch.uint8"),
    (_shape, r"pixels_newest.memmap is 211,680 bytes, but .* shape \[30, 84, 85\]"),
    (_num_actions, r"stores actions 0..5, but metadata.json says num_actions: 2"),
    (_frames_count, r"room for 30 transitions, metadata.json says frames: 60"),
    (_missing, r"index.memmap is missing"),
])
def test_a_data_folder_at_odds_with_its_metadata_is_refused_and_left_as_it_was(frames, tmp_path, edit, message):
    folder = tmp_path / "data"
    shutil.copytree(frames, folder)
    edit(folder)
    before = _digest(folder)
    with pytest.raises(ValueError, match=message):
        load_frame_buffer(folder)
    assert _digest(folder) == before


def test_a_sound_data_folder_read_and_sampled_is_left_as_it_was(frames, tmp_path):
    folder = tmp_path / "data"
    shutil.copytree(frames, folder)
    before = _digest(folder)
    rb, meta = load_frame_buffer(folder)
    batch = rb.sample(8)
    assert batch["pixels"].shape == (8, 4, 84, 84) and int(batch["action"].max()) < meta["num_actions"]
    del rb, batch
    assert _digest(folder) == before


def test_a_data_folder_is_mapped_read_only_by_the_os(frames, tmp_path):
    # A write into a loaded data buffer cannot reach the folder: the files are mapped
    # read-only, so the write faults (the process dies by SIGSEGV) and the file is unchanged.
    import subprocess
    import sys

    folder = tmp_path / "data"
    shutil.copytree(frames, folder)
    before = _digest(folder)
    code = ("import sys; from gats_rl.data.frames import load_frame_buffer; rb, _ = load_frame_buffer(sys.argv[1]); "
            "rb._storage._storage['action'][0] = 5; print('written')")
    res = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "written" not in res.stdout, (res.returncode, res.stdout, res.stderr[-500:])
    assert _digest(folder) == before
