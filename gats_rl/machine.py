"""What this machine has, checked before a run starts or allocates: the device a config
names, the logger backend's package, and room in memory or on disk for what a setting
asks to allocate. Each check raises :class:`~gats_rl.schema.ConfigError` (exit status 2)
naming the key, the value and what the machine has."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

from gats_rl.schema import ConfigError

__all__ = ["available_memory", "free_disk", "check_device", "check_logger_backend", "check_room", "check_machine",
           "LOGGER_PACKAGES"]

#: The package each ``logger.backend`` needs (TorchRL imports it when the logger is made).
LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable``; the total where unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def free_disk(path: str | Path) -> int:
    """Free bytes on the file system that holds ``path`` (or its nearest existing parent)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def _gib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB"


def check_room(nbytes: float, key: str, value, *, where: str = "memory", path=None, hint: str = "") -> None:
    """Refuses an allocation of ``nbytes`` that ``key = value`` asks for when the machine
    lacks the room: in ``"memory"`` (available RAM) or on ``"disk"`` under ``path``."""
    have = available_memory() if where == "memory" else free_disk(path)
    if nbytes > have:
        place = "memory available" if where == "memory" else f"free on the disk of {path}"
        raise ConfigError(f"{key} = {value!r} needs about {_gib(nbytes)} of {where}, and this machine has "
                          f"{_gib(have)} {place}" + (f"; {hint}" if hint else ""))


def check_device(device) -> None:
    """``device`` (null: the CPU) exists on this machine."""
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"device = {device!r} is not a device: use cpu, cuda, cuda:N or mps (or null)") from None
    if dev.type == "cpu":
        return
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if dev.index is None and count or dev.index is not None and dev.index < count:
            return
        raise ConfigError(f"device = {device!r} does not exist on this machine ({count} CUDA device(s)); "
                          f"use device: cpu")
    if dev.type == "mps" and torch.backends.mps.is_available():
        return
    raise ConfigError(f"device = {device!r} is not available on this machine; use device: cpu")


def check_logger_backend(backend) -> None:
    """The package ``logger.backend`` needs is installed (checked before anything is written)."""
    package = LOGGER_PACKAGES.get(backend)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ConfigError(f"logger.backend = {backend!r} needs the package {package!r}, which is not installed "
                          f"(pip install {package}); or use logger.backend: csv")


def check_machine(cfg: dict) -> None:
    """The machine checks a config's run needs before it starts: its device and its logger."""
    check_device(cfg.get("device"))
    check_logger_backend((cfg.get("logger") or {}).get("backend"))
