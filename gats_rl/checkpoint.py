"""Atomic checkpoints that load with ``weights_only=True``, and RNG state capture.

A checkpoint is written to a temporary file in the same folder, flushed to disk
and moved over the old one with ``os.replace``, so a crash at any moment leaves
either the old or the new checkpoint, never a torn one.
"""

from __future__ import annotations

import copy
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "atomic_save",
    "load_checkpoint",
    "atomic_replace_dir",
    "rng_state",
    "set_rng_state",
    "check_config_compatible",
]


def atomic_save(obj: Any, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_checkpoint(path: str | Path) -> dict:
    return torch.load(Path(path), map_location="cpu", weights_only=True)


def atomic_replace_dir(write_fn, path: str | Path) -> None:
    """Calls ``write_fn(tmp_dir)`` and then swaps ``tmp_dir`` in for ``path``.

    Between the two renames a crash leaves ``path.old``, which
    :func:`recover_dir` puts back.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    old = path.with_name(path.name + ".old")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_fn(tmp)
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old)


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
    value that their absence means (the behaviour those checkpoints were trained with);
    a saved config that lacks one is compared as if it held that value."""
    if added:
        saved = copy.deepcopy(saved)
        for dotted, value in added.items():
            *parents, leaf = dotted.split(".")
            node = saved
            for part in parents:
                node = node.get(part) if isinstance(node, dict) else None
            if isinstance(node, dict) and leaf not in node:
                node[leaf] = value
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
