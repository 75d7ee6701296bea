"""A run folder and its lifecycle, written once for every job that trains: the DQN / GATS
loop (:mod:`gats_rl.trainers.loop`), ``gats-rl gdm train`` (:mod:`gats_rl.trainers.gdm`)
and the Goldfish study.

A run folder holds ``config.yaml``, ``checkpoint.pt`` with its ``state/<version>/``
folders (one atomic state: :func:`gats_rl.checkpoint.save_run_state`), the logger's
files under ``logs/`` and the job's outputs. :class:`RunFolder` is what a job does with
it, in order:

1. ``RunFolder(path, cfg, resume=...)``: a new run refuses a folder that holds
   anything (a checkpoint, a config, logs); a resumed one loads ``checkpoint.pt`` (``weights_only=True``), removes
   what a killed save left behind, brings the checkpoint's config up to the current
   schema and refuses settings that changed, except ``mutable`` ones
   (:attr:`RunFolder.state`);
2. :meth:`seed`: torch's and numpy's global RNGs from ``seed``;
3. (the job builds its parts, then restores them from :attr:`state`)
4. :meth:`resumed_at`: the RNG states of the checkpoint back, and the logs cut back to
   its step, so that no step is logged twice;
5. :meth:`write_config`; then :meth:`log` while the job runs, and :meth:`save` at
   every checkpoint.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
from torchrl.record.loggers import get_logger

from gats_rl.checkpoint import (
    atomic_write_text,
    check_config_compatible,
    check_inside,
    check_state_folders,
    clean_run_dir,
    load_checkpoint,
    portable_paths,
    recover_dir,
    save_run_state,
    set_rng_state,
    state_folder,
    truncate_scalar_logs,
)
from gats_rl.config import migrate_config
from gats_rl.machine import check_machine
from gats_rl.schema import absent_values

__all__ = ["RunFolder", "RunFolderBusy", "RunInterrupted", "stop_on_sigint"]

#: Run folders this process holds the lock of: resolved path -> the lock file's descriptor.
_HELD: dict[str, int] = {}


class RunFolderBusy(FileExistsError):
    """Another process is running in this run folder."""


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT at a step's end, after writing its checkpoint."""

    def __init__(self, run_dir, at: str):
        super().__init__(f"interrupted at {at}; checkpoint written in {run_dir}")
        self.run_dir, self.at = Path(run_dir), at


class _StopFlag:
    asked = False


@contextlib.contextmanager
def stop_on_sigint(flag=None):
    """Within it, SIGINT sets ``flag.asked`` instead of raising where the run happens to be
    (in the middle of an update, or of a save): the run checks the flag at a step's end,
    writes its checkpoint and raises :class:`RunInterrupted`. A second SIGINT raises
    ``KeyboardInterrupt`` at once (the checkpoints are atomic, so even that loses nothing
    but the steps since the last one). ``flag``: any object with an ``asked`` attribute
    (default a new one; the Goldfish study passes the flag its engine reads), unset again
    on leaving. Outside the main thread, the flag is left to others."""
    flag = _StopFlag() if flag is None else flag
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def on_sigint(*_):
        if flag.asked:
            raise KeyboardInterrupt
        flag.asked = True

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, old)
        flag.asked = False


def _drop_inherited_locks() -> None:
    # A forked child (a collector worker) shares the lock's open file; closing its copy
    # means the lock goes with the run's own process, even if a worker lingers after it.
    # (Python opens the lock file non-inheritable, so an exec'd child never holds it.)
    for fd in _HELD.values():
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_inherited_locks)


class RunFolder:
    """One run's folder: its resume guard, checkpoint, config, logs and outputs.

    Args:
        path: the folder (created by the first file written in it).
        cfg: the run's validated config.
        resume: continue from ``checkpoint.pt`` in ``path``.
        mutable: dotted settings that may differ between the checkpoint and ``cfg``
            (``collector.total_frames``: a run may be extended).
        require_checkpoint: with ``resume``, a folder without ``checkpoint.pt`` is an
            error; otherwise the run starts again from step 0, and what it logged
            before (and what a killed save left) goes.

    Attributes:
        state: the checkpoint's state, its config migrated and checked, or None for a
            run that starts at step 0.
    """

    def __init__(self, path: str | Path, cfg: dict, *, resume: bool = False, mutable: Iterable[str] = (),
                 require_checkpoint: bool = False):
        check_machine(cfg)  # its device and logger package, before anything in the folder is touched
        self.path, self.cfg = Path(path), cfg
        self.state: dict | None = None
        self._logger = None
        ckpt = self.checkpoint_path
        if self.path.exists():  # (before anything in it is read, cleaned or cut back)
            self.lock()
            check_inside(self.path)
        if resume and require_checkpoint and not ckpt.exists():
            raise ValueError(f"--resume: {self.path} holds no checkpoint.pt")
        if not resume and ckpt.exists():
            raise FileExistsError(f"{self.path} already holds a checkpoint; resume it or choose another run dir")
        used = sorted(p.name for p in self.path.iterdir() if p.name != ".lock") if self.path.is_dir() else []
        if not resume and used:
            # A new run into an old folder would log its steps after the old ones, and mix its
            # outputs with theirs.
            shown = ", ".join(used[:4]) + (f" and {len(used) - 4} more" if len(used) > 4 else "")
            raise FileExistsError(f"{self.path} is a used run folder (it holds {shown}): resume that run, "
                                  f"or choose another run dir (or empty this one)")
        if resume and ckpt.exists():
            state = load_checkpoint(ckpt)
            check_state_folders(self.path, state)
            clean_run_dir(self.path, keep=state.get("folders"))  # what a killed save left behind
            state["config"] = migrate_config(state["config"])
            check_config_compatible(state["config"], cfg, mutable=tuple(mutable), added=absent_values())
            self.state = state
        elif resume:
            # Killed before its first checkpoint: the run starts again from step 0, so
            # what it logged before goes (and what a killed save left behind).
            clean_run_dir(self.path, keep={})
            truncate_scalar_logs(self.path / "logs", -1)
        # (the folder itself is made by the first file written: a job that fails its own
        # checks before then leaves nothing behind)

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    def lock(self) -> None:
        """One run per folder: an exclusive ``flock`` on ``RUN/.lock``, held until this
        process ends (the kernel drops it with the process, so a killed run never leaves a
        stale lock). A second process on the folder gets :class:`RunFolderBusy`, naming the
        holder's pid. Taken when the folder exists at start and before the first file is
        written; a process that holds it already (a run resumed in-process) keeps it."""
        try:
            import fcntl
        except ImportError:  # (not on Windows: no lock there)
            return
        key = str(self.path.resolve())
        if key in _HELD:
            return
        self.path.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunFolderBusy(f"{self.path} is in use by another run (pid {holder}): wait for it to end, "
                                f"or choose another run dir") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[key] = fd

    # ------------------------------------------------------------------ RNG and resume
    def seed(self) -> int:
        """Seeds torch's and numpy's global RNGs with ``cfg["seed"]``; returns it."""
        seed = int(self.cfg["seed"])
        torch.manual_seed(seed)
        np.random.seed(seed)
        return seed

    def resumed_at(self, step: int) -> None:
        """After the job restored its parts from :attr:`state`: the checkpoint's RNG states
        back, and the rows logged after ``step`` (logged again from here) dropped."""
        set_rng_state(self.state["rng"])
        truncate_scalar_logs(self.path / "logs", step)

    def folder(self, name: str) -> Path | None:
        """Where the checkpoint keeps its folder ``name`` (older runs kept it at ``RUN/name``), or None."""
        if self.state.get("folders") is not None:
            return state_folder(self.path, self.state, name)
        legacy = recover_dir(self.path / name)
        return legacy if legacy.exists() else None

    def save(self, state: dict, folders: dict[str, Callable[[Path], None]] | None = None) -> None:
        """``checkpoint.pt`` holding ``state``, with ``folders`` (name -> writer) as one atomic state."""
        self.lock()
        check_inside(self.path)  # (a link planted while the run ran: its old versions are not removed through it)
        save_run_state(self.path, state, folders)

    # ------------------------------------------------------------------ files
    def write_config(self) -> None:
        """``config.yaml`` (atomically: ``--resume`` reads it)."""
        import yaml

        self.lock()
        atomic_write_text(self.path / "config.yaml", yaml.safe_dump(self.cfg, sort_keys=False))

    def write_json(self, name: str, record: dict, path_keys: Iterable[str] = ()) -> None:
        """``record`` as ``name``, its ``path_keys`` relative to the folder (committed results
        must not carry the absolute paths of the machine that made them)."""
        self.lock()
        atomic_write_text(self.path / name, json.dumps(portable_paths(record, self.path, tuple(path_keys)), indent=2))

    # ------------------------------------------------------------------ logs
    @property
    def logger(self):
        """The ``torchrl.record.loggers`` logger of ``logger.backend`` under ``logs/`` (None: no logger)."""
        if self._logger is None:
            backend = self.cfg["logger"]["backend"]
            self.lock()
            self._logger = get_logger(backend, logger_name=str(self.path), experiment_name="logs") if backend else None
        return self._logger

    def log(self, name: str, value, step: int) -> None:
        if self.logger is not None:
            self.logger.log_scalar(name, float(value), step=step)
