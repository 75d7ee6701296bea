"""What every script in ``benchmarks/`` shares: the timers, the printed table, the JSON file.

The scripts import it as ``from _common import ...``: run as ``python benchmarks/<name>.py``,
Python puts ``benchmarks/`` first on ``sys.path``.

* :func:`median_time`: median seconds of a call over repeats, after warm-up calls (GPU work
  synchronised or timed with CUDA events; optionally a minimum total time or a budget).
* :func:`steps_per_second`: a step function run for a fixed time, as a rate.
* :func:`interleaved_medians`: several cases repeated in turn, so that machine noise hits
  every case alike; the samples and their medians.
* :class:`Column`, :class:`Table`, :func:`print_table`: the results table, printed row by
  row as results arrive (flushed) or all at once.
* :func:`machine_info`, :func:`write_results`: the JSON results file, with the date, the
  platform, the CPU model, the Python / torch / torchrl versions, torch's threads and, when
  a device is given, the device and GPU name.
* :func:`make_parser`, :func:`default_out`: the command line's common parts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import platform
import statistics
import time
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).parent / "results"


# --------------------------------------------------------------------------- command line


def make_parser(doc: str | None) -> argparse.ArgumentParser:
    """The scripts' parser: the module docstring as description, kept as written."""
    return argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def default_out(name: str) -> str:
    """``benchmarks/results/<name>.json``, the default for ``--out``."""
    return str(RESULTS_DIR / f"{name}.json")


# --------------------------------------------------------------------------- timing


def _as_device(device):
    if device is None:
        return None
    import torch

    return torch.device(device)


def _cuda_sync(device) -> None:
    if device is not None and device.type == "cuda":
        import torch

        torch.cuda.synchronize(device)


def median_time(
    fn: Callable[[], Any],
    repeats: int = 3,
    *,
    warmup: int = 1,
    device=None,
    cuda_timing: str = "wall",
    min_seconds: float = 0.0,
    budget_s: float = math.inf,
) -> float:
    """Median seconds of ``fn()`` over ``repeats`` timed calls, after ``warmup`` untimed ones.

    On a CUDA ``device``, ``cuda_timing="wall"`` synchronises before and after each call
    (wall time of the finished work); ``"events"`` times each call with CUDA events (GPU
    time, not host launch time). Elsewhere: ``time.perf_counter``.

    ``min_seconds``: keep calling past ``repeats`` until that much wall time has passed
    since the warm-up. ``budget_s``: stop early (after at least one call) once the timed
    calls sum past it.
    """
    if cuda_timing not in ("wall", "events"):
        raise ValueError(f"cuda_timing must be 'wall' or 'events', got {cuda_timing!r}")
    device = _as_device(device)
    on_cuda = device is not None and device.type == "cuda"
    for _ in range(warmup):  # warm-up (and compilation, with torch.compile)
        fn()
    times: list[float] = []
    t_end = time.perf_counter() + min_seconds
    while len(times) < repeats or time.perf_counter() < t_end:
        if on_cuda and cuda_timing == "events":
            import torch

            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            times.append(start.elapsed_time(end) / 1e3)
        else:
            _cuda_sync(device)
            t0 = time.perf_counter()
            fn()
            _cuda_sync(device)  # wall time of the finished work, on GPUs too
            times.append(time.perf_counter() - t0)
        if sum(times) > budget_s:
            break
    return statistics.median(times)


def steps_per_second(step: Callable[[], int], seconds: float) -> float:
    """Call ``step()`` (it returns how many steps it made) for ``seconds``; steps per second."""
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += step()
    return steps / (time.perf_counter() - t0)


def interleaved_medians(
    cases: Mapping[Hashable, Callable[[], float]], repeats: int
) -> tuple[dict[Hashable, list[float]], dict[Hashable, float]]:
    """Run every case once per round, ``repeats`` rounds (interleaved, so that machine noise
    hits every case alike); each case's samples and their median."""
    samples: dict[Hashable, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for key, fn in cases.items():
            samples[key].append(fn())
    return samples, {k: statistics.median(v) for k, v in samples.items()}


# --------------------------------------------------------------------------- table


@dataclass(frozen=True)
class Column:
    """One column: its header, the row's key (or a function of the row), a format spec for
    the value (``".2f"``, ``",.0f"``...; strings are printed as they are, ``None`` as ``-``),
    its width (at least the header's) and alignment."""

    header: str
    key: str | Callable[[Mapping[str, Any]], Any]
    fmt: str = ""
    width: int = 0
    align: str = ">"

    @property
    def size(self) -> int:
        return max(self.width, len(self.header))

    def cell(self, row: Mapping[str, Any]) -> str:
        value = self.key(row) if callable(self.key) else row.get(self.key)
        if value is None:
            text = "-"
        elif isinstance(value, str):
            text = value
        else:
            text = format(value, self.fmt)
        return f"{text:{self.align}{self.size}}"


class Table:
    """A results table printed as rows arrive: :meth:`header` once, then :meth:`row`."""

    def __init__(self, columns: Sequence[Column], title: str | None = None, sep: str = "  "):
        self.columns, self.title, self.sep = list(columns), title, sep

    def header(self) -> None:
        if self.title:
            print(self.title)
        print(self.sep.join(f"{c.header:{c.align}{c.size}}" for c in self.columns).rstrip(), flush=True)

    def row(self, row: Mapping[str, Any]) -> None:
        print(self.sep.join(c.cell(row) for c in self.columns).rstrip(), flush=True)


def print_table(rows: Iterable[Mapping[str, Any]], columns: Sequence[Column], title: str | None = None,
                sep: str = "  ") -> None:
    """Print ``rows`` (dicts) under ``columns`` at once."""
    table = Table(columns, title, sep)
    table.header()
    for row in rows:
        table.row(row)


# --------------------------------------------------------------------------- results file


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux; ``platform.processor()`` elsewhere,
    which on Linux is often empty)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info(device=None) -> dict[str, Any]:
    """The date and what the numbers were measured on; ``device`` adds ``device`` and ``gpu``
    (the CUDA device's name, else ``None``)."""
    import torch

    info: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": platform.platform(),
        "processor": platform.processor(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": _version("torchrl"),
        "threads": torch.get_num_threads(),
    }
    device = _as_device(device)
    if device is not None:
        info["device"] = str(device)
        info["gpu"] = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    return info


def write_results(path: str | Path, results: Mapping[str, Any], device=None) -> Path:
    """Write ``{machine_info(device), **results}`` as indented JSON to ``path`` (its folder
    made if needed) and print where."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**machine_info(device), **results}, indent=2))
    print(f"wrote {path}")
    return path
