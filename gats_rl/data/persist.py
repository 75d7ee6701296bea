"""Replay buffers on disk as plain data only: memory-mapped tensors and JSON.

TorchRL's ``ReplayBuffer.loads`` unpickles ``prefetch.pkl`` (and tensordict's
``load_memmap`` unpickles ``other.pickle`` / ``pickle.pkl`` non-tensor fields), so
loading a folder someone else wrote could run their code. Frame folders and run
folders are what people share, so the package never calls it: :func:`save_buffer`
writes TorchRL's dump and deletes the pickle it does not need, and :func:`load_buffer`
refuses any folder holding a file other than ``*.memmap`` / ``*.json`` before it reads
the storage, writer and sampler through their own (JSON and memmap) loaders.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from torchrl.data import ReplayBuffer

__all__ = ["UnsafeDataError", "check_plain_data", "check_memmaps", "save_buffer", "load_buffer", "PLAIN_SUFFIXES"]

#: The only kinds of file read from a buffer folder.
PLAIN_SUFFIXES = (".memmap", ".json")


class UnsafeDataError(ValueError):
    """A folder where plain data is expected holds something that could run code when loaded."""


def check_plain_data(path: str | Path, what: str = "buffer folder") -> Path:
    """Raises :class:`UnsafeDataError` unless every file under ``path`` is a ``.memmap``
    tensor or ``.json`` metadata (no pickles, no torch files, no links out of the folder)."""
    path = Path(path)
    if path.is_symlink():
        raise UnsafeDataError(f"refusing to read {what} {str(path)!r}: it is a symbolic link")
    if not path.is_dir():
        raise UnsafeDataError(f"{what} {str(path)!r} is not a folder")
    root = path.resolve()
    for dirpath, dirnames, filenames in os.walk(path, followlinks=False):
        for name in [*filenames, *dirnames]:
            f = Path(dirpath) / name
            if f.is_symlink():
                raise UnsafeDataError(f"refusing to read {what} {str(path)!r}: {str(f)!r} is a symbolic link; "
                                      f"only plain files are read from it")
            if name in filenames and f.suffix not in PLAIN_SUFFIXES:
                hint = (" TorchRL's own dumps write it; it is never needed to read the data (the .memmap files), "
                        "so delete it if the folder is otherwise yours" if name == "prefetch.pkl" else "")
                raise UnsafeDataError(
                    f"refusing to read {what} {str(path)!r}: it holds {str(f.relative_to(path))!r}, and only memory-mapped "
                    f"tensors ({PLAIN_SUFFIXES[0]}) and JSON metadata ({PLAIN_SUFFIXES[1]}) are read from disk here "
                    f"(a pickled file can run code when loaded).{hint}")
        if not Path(dirpath).resolve().is_relative_to(root):
            raise UnsafeDataError(f"refusing to read {what} {str(path)!r}: {dirpath!r} lies outside it")
    return path


def check_memmaps(storage_dir: str | Path, what: str = "buffer folder", dtypes: dict | None = None) -> dict:
    """Checks every tensor a saved storage's ``meta.json`` files describe against its
    ``.memmap`` file before anything maps it: a known torch dtype, the same leading size
    for all, and a file of exactly ``prod(shape) * itemsize`` bytes. TorchRL's loader maps
    the files read-write at the size the metadata says, so a truncated file (or an edited
    dtype or shape) would be grown on disk and read as zeros; here it is a ``ValueError``
    naming the file, and the file is left byte for byte as it was. ``dtypes``: required
    dtypes by key (``"next/pixels"``). Returns ``{key: (shape, dtype, file)}``."""
    import math

    import torch

    root = Path(storage_dir)
    found, rows = {}, set()
    for meta_file in sorted(root.rglob("meta.json")):
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{what}: {meta_file} is not readable JSON ({err})") from None
        if not isinstance(meta, dict):
            raise ValueError(f"{what}: {meta_file} is not a tensordict's metadata")
        for key, entry in meta.items():
            if not isinstance(entry, dict) or "dtype" not in entry:
                continue
            rel = (meta_file.parent / key).relative_to(root).as_posix()
            name = str(entry.get("dtype"))
            dtype = getattr(torch, name.removeprefix("torch."), None) if name.startswith("torch.") else None
            shape = entry.get("shape")
            if not isinstance(dtype, torch.dtype) or not isinstance(shape, list) or not all(
                    isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape) or not shape:
                raise ValueError(f"{what}: {meta_file} describes {key!r} as {name} of shape {shape!r}, which is not "
                                 f"a tensor a replay buffer stores")
            if dtypes and rel in dtypes and dtype != dtypes[rel]:
                raise ValueError(f"{what}: {meta_file} says {key!r} is {name}; it must be {dtypes[rel]}")
            file = meta_file.parent / f"{key}.memmap"
            expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
            size = file.stat().st_size if file.is_file() else None
            if size != expected:
                has = "missing" if size is None else f"{size:,} bytes"
                raise ValueError(f"{what}: {file} is {has}, but {meta_file} says {key!r} is {name} of shape {shape} "
                                 f"({expected:,} bytes); the file was left as it is")
            rows.add(shape[0])
            found[rel] = (shape, dtype, file)
    if len(rows) > 1:
        raise ValueError(f"{what}: its tensors have different numbers of rows {sorted(rows)} in their metadata")
    return found


def save_buffer(buffer: ReplayBuffer, path: str | Path) -> None:
    """TorchRL's ``dumps`` of ``buffer`` to ``path``, left as plain data only."""
    path = Path(path)
    buffer.dumps(path)
    # Written by every dump (the prefetch queue, empty here: these buffers do not prefetch).
    (path / "prefetch.pkl").unlink(missing_ok=True)
    if (path / "transform.t").exists():
        raise RuntimeError(f"{path}: the buffer's transform has state ({path / 'transform.t'}), which cannot be "
                           f"saved as plain data")


def load_buffer(buffer: ReplayBuffer, path: str | Path, what: str = "buffer folder") -> ReplayBuffer:
    """Fills ``buffer`` from a :func:`save_buffer` folder after :func:`check_plain_data`;
    raises :class:`UnsafeDataError` on anything but memmaps and JSON, ``ValueError`` on
    a folder that is not a buffer dump."""
    path = check_plain_data(path, what)
    if not (path / "storage" / "storage_metadata.json").exists() or not (path / "buffer_metadata.json").exists():
        raise ValueError(f"{what} {str(path)!r} is not a saved replay buffer (no storage/storage_metadata.json "
                         f"and buffer_metadata.json)")
    path = path.absolute()
    check_memmaps(path / "storage", what)  # (before TorchRL's loader maps, and may resize, the files)
    # The components' own loaders read only JSON and memmaps (no pickle file can exist here).
    buffer._storage.loads(path / "storage")
    if (path / "sampler").exists():
        buffer._sampler.loads(path / "sampler")
    if (path / "writer").exists():
        buffer._writer.loads(path / "writer")
    with open(path / "buffer_metadata.json") as f:
        meta = json.load(f)
    if not isinstance(meta, dict) or not isinstance(meta.get("batch_size"), (int, type(None))):
        raise ValueError(f"{what} {str(path)!r}: buffer_metadata.json is not a replay buffer's metadata")
    buffer._batch_size = meta["batch_size"]
    return buffer
