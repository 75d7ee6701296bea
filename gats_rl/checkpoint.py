"""Atomic checkpoints that load with ``weights_only=True``, and RNG state capture.

A checkpoint is written to a temporary file in the same folder, flushed to disk
and moved over the old one with ``os.replace``, so a crash at any moment leaves
either the old or the new checkpoint, never a torn one.

A run's whole state (``checkpoint.pt`` plus folders such as the replay buffer) is
one atomic state (:func:`save_run_state`): the folders are written first into a new
version folder ``state/<tag>/``, then ``checkpoint.pt``, which names that version, is
replaced in one ``os.replace``, and only then are older versions removed. Whatever
moment a kill comes, ``checkpoint.pt`` names a complete set of folders.
:func:`clean_run_dir` removes what a killed save left behind (``*.tmp`` files,
unnamed versions), and :func:`truncate_scalar_logs` cuts the logs back to the
checkpoint on resume, so that rows are never logged twice.
"""

from __future__ import annotations

import copy
import os
import random
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "atomic_save",
    "load_checkpoint",
    "atomic_write_text",
    "rng_state",
    "set_rng_state",
    "check_config_compatible",
    "CheckpointError",
    "save_run_state",
    "clean_run_dir",
    "truncate_scalar_logs",
    "crash_point",
    "portable_paths",
    "check_inside",
    "check_state_folders",
]


def portable_paths(record: dict, base, keys) -> dict:
    """A copy of ``record`` whose ``keys`` (paths) are relative to the folder ``base`` the
    record is written to: committed result files must not carry the absolute paths of the
    machine that made them. Keys absent or ``None`` are left alone."""
    import os

    out = dict(record)
    for key in keys:
        if out.get(key) is not None:
            out[key] = os.path.relpath(os.path.abspath(str(out[key])), os.path.abspath(str(base)))
    return out

#: Folder of a run's state versions (see :func:`save_run_state`).
STATE_DIR = "state"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read: damaged, not a gats_rl checkpoint, or unsafe."""


def crash_point(label: str) -> None:
    """Test hook: ``GATS_RL_CRASH_AT=label[:n]`` kills the process (``os._exit(86)``, no
    cleanup, like a SIGKILL) the ``n``-th time (default 1st) it reaches ``label``."""
    spec = os.environ.get("GATS_RL_CRASH_AT")
    if not spec:
        return
    name, _, nth = spec.rpartition(":")
    if not nth.isdigit():
        name, nth = spec, "1"
    if name != label:
        return
    _CRASH_COUNTS[label] = _CRASH_COUNTS.get(label, 0) + 1
    if _CRASH_COUNTS[label] >= int(nth or 1):
        os._exit(86)


_CRASH_COUNTS: dict[str, int] = {}


def atomic_save(obj: Any, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        crash_point("checkpoint_written")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)  # (the rename itself on disk: a power cut keeps the new file)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Writes ``text`` to ``path`` through a temporary file and ``os.replace``: a kill
    leaves the old file or the new one (a run's ``config.yaml``, which ``--resume`` reads)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def state_folder(run_dir: str | Path, state: dict, name: str) -> Path | None:
    """Where the checkpoint ``state`` keeps its folder ``name`` (None: it keeps none).
    Only a version folder inside ``RUN/state/`` is accepted, whatever the file says."""
    run = Path(run_dir)
    rel = (state.get("folders") or {}).get(name)
    if rel is None:
        return None
    path = run / str(rel)
    if Path(str(rel)).is_absolute() or ".." in Path(str(rel)).parts or not path.resolve().is_relative_to(
            (run / STATE_DIR).resolve()):
        raise CheckpointError(f"checkpoint {run / 'checkpoint.pt'} names {rel!r} for its {name}, which is not a "
                              f"version folder inside {run / STATE_DIR}")
    return path


def check_inside(run_dir: str | Path) -> None:
    """Raises :class:`CheckpointError` if anything in the run folder ``run_dir`` is a symbolic
    link: a resume deletes stale state versions and cuts logs back, and must only ever touch
    the run's own files, never a link's target. Called before anything is read, cleaned or cut."""
    run = Path(run_dir)
    if not run.is_dir():
        return
    for root, dirs, files in os.walk(run, followlinks=False):
        for name in [*dirs, *files]:
            path = Path(root) / name
            if path.is_symlink():
                raise CheckpointError(f"{path} is a symbolic link (to {os.readlink(path)}): every part of a run "
                                      f"folder must lie inside it, since a resume deletes and cuts back its own "
                                      f"files; put the folder itself there instead of the link")


def check_state_folders(run_dir: str | Path, state: dict) -> None:
    """Every folder a checkpoint names is a version folder inside ``RUN/state/`` that exists,
    checked before any cleanup (which keeps only the named versions): a crafted or damaged
    checkpoint is refused before it can get the real state deleted."""
    run = Path(run_dir)
    folders = state.get("folders") or {}
    if not isinstance(folders, dict):
        raise CheckpointError(f"checkpoint {run / 'checkpoint.pt'} is damaged: its folders are a "
                              f"{type(folders).__name__}, not a mapping")
    for name in folders:
        path = state_folder(run, state, name)
        rel = Path(str(folders[name]))
        if len(rel.parts) != 3 or not path.exists():
            raise CheckpointError(f"checkpoint {run / 'checkpoint.pt'} names {str(rel)!r} for its {name}, which is not "
                                  f"an existing {STATE_DIR}/<version>/{name}; nothing was removed")


#: Folders of runs written before checkpoints had versions (removed by the first new save).
LEGACY_FOLDERS = ("buffer", "buffer.old", "buffer.tmp", "generated_buffer", "generated_buffer.old",
                  "generated_buffer.tmp")


def load_checkpoint(path: str | Path, *, mmap: bool = False) -> dict:
    """``torch.load(path, weights_only=True)``: tensors and plain data only, nothing is
    unpickled. A damaged, foreign or malicious file raises :class:`CheckpointError`.
    ``mmap``: the tensors are mapped from the file, read only where used."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file (a run folder's is "
                              f"RUN/checkpoint.pt)")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError, ... on a bad file
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"checkpoint {path} is damaged or not a gats_rl checkpoint ({type(err).__name__}: {first[:200]}); "
            f"it was read with weights_only=True, so nothing in it ran") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} is damaged or not a gats_rl checkpoint: it holds a "
                              f"{type(state).__name__}, not a dict")
    return state


def save_run_state(run_dir: str | Path, state: dict, folders: dict | None = None) -> dict:
    """Writes a run's state atomically: ``folders`` (name -> ``write(dir)``) into a new
    ``state/<tag>/<name>``, then ``checkpoint.pt`` holding ``state`` plus
    ``state["folders"]`` (name -> path relative to ``run_dir``), then removes the older
    versions. Returns ``state["folders"]``."""
    run = Path(run_dir)
    written = {}
    if folders:
        tag = f"v{time.time_ns():x}"
        version = run / STATE_DIR / tag
        version.mkdir(parents=True)
        for name, write in folders.items():
            crash_point(f"before_folder:{name}")
            write(version / name)
            written[name] = f"{STATE_DIR}/{tag}/{name}"
        _fsync_tree(version)  # every file and folder of the new version on disk ...
        _fsync_dir(version.parent)
    crash_point("before_checkpoint")
    atomic_save({**state, "folders": written}, run / "checkpoint.pt")
    crash_point("after_checkpoint")
    clean_run_dir(run, keep=written)  # ... and the checkpoint naming it, before the old one goes
    return written


def _fsync_tree(folder: Path) -> None:
    for root, _dirs, files in os.walk(folder):
        for name in files:
            fd = os.open(os.path.join(root, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(root))


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def clean_run_dir(run_dir: str | Path, keep: dict | None = None) -> None:
    """Removes what a killed save may leave: ``checkpoint.pt.*.tmp`` files and state
    versions other than those ``keep`` names (default: the ones ``checkpoint.pt`` names)."""
    run = Path(run_dir)
    for tmp in [*run.glob("checkpoint.pt.*.tmp"), *run.glob("config.yaml.*.tmp")]:
        tmp.unlink(missing_ok=True)
    if keep:  # a versioned checkpoint exists: the pre-version folders are stale copies
        for name in LEGACY_FOLDERS:
            if (run / name).is_dir():
                shutil.rmtree(run / name, ignore_errors=True)
    if keep is None:
        keep = {}
        if (run / "checkpoint.pt").exists():
            keep = load_checkpoint(run / "checkpoint.pt").get("folders") or {}
    keep_versions = {Path(p).parts[1] for p in keep.values() if len(Path(p).parts) > 1}
    state_dir = run / STATE_DIR
    if state_dir.is_dir():
        for version in state_dir.iterdir():
            if version.name not in keep_versions:
                shutil.rmtree(version, ignore_errors=True)


def truncate_scalar_logs(log_dir: str | Path, max_step: int) -> int:
    """Drops the rows of every CSV scalar log (``step,value``, TorchRL's CSV logger) under
    ``log_dir`` whose step is past ``max_step``; returns how many rows went. A resumed run
    logs those steps again, so the logs of a killed-and-resumed run equal an
    uninterrupted run's up to the checkpoint and hold no step twice."""
    dropped = 0
    for path in Path(log_dir).rglob("*.csv"):
        lines = path.read_text().splitlines(keepends=True)
        keep = []
        for line in lines:
            step = line.split(",", 1)[0]
            if step.lstrip("-").isdigit() and int(step) > max_step:
                dropped += 1
                continue
            keep.append(line)
        if len(keep) != len(lines):
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(keep))
            os.replace(tmp, path)
    return dropped


def recover_dir(path: str | Path) -> Path:
    path = Path(path)
    old = path.with_name(path.name + ".old")
    if not path.exists() and old.exists():
        os.replace(old, path)
    return path


def rng_state() -> dict:
    """Torch, numpy and Python RNG states, in types that ``weights_only`` accepts."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": list(_to_lists(random.getstate())),
    }


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, tuple | list) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, list) else x


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    random.setstate(_to_tuples(state["python"]))


def check_config_compatible(saved: dict, current: dict, *, mutable: tuple[str, ...], prefix: str = "",
                            added: dict | None = None) -> None:
    """Raises a ValueError naming every setting that differs between a checkpoint's
    config and the current one, except those under ``mutable`` dotted prefixes
    (e.g. ``collector.total_frames``: extending a run is allowed).

    ``added``: dotted settings introduced after older checkpoints were written, with the
    value that their absence means (the behaviour those checkpoints were trained with;
    :func:`gats_rl.schema.absent_values`); a config (saved, or current when it is the
    run's own older ``config.yaml``) that lacks one, in a section it has, is compared as if
    it held that value."""
    if added:
        from gats_rl.schema import fill_missing

        saved, current = (fill_missing(copy.deepcopy(c), added) for c in (saved, current))
    diffs = _diff(saved, current, prefix)
    diffs = [d for d in diffs if not any(d[0] == m or d[0].startswith(m + ".") for m in mutable)]
    if diffs:
        lines = "; ".join(f"{k}: checkpoint has {a!r}, config has {b!r}" for k, a, b in diffs)
        raise ValueError(f"checkpoint was written by another config ({lines}). Use the same settings to resume, "
                         f"or start a new run directory.")


def _diff(a, b, prefix):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            key = f"{prefix}{k}"
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), key + ".")
        return out
    return [] if a == b else [(prefix.rstrip("."), a, b)]
