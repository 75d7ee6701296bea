"""What every script in ``benchmarks/`` shares: the timers, the printed table, the JSON file.

The scripts import it as ``from _common import ...``: run as ``python benchmarks/<name>.py``,
Python puts ``benchmarks/`` first on ``sys.path``.

* :func:`median_time`: median seconds of a call over repeats, after warm-up calls (GPU work
  synchronised or timed with CUDA events; optionally a minimum total time or a budget).
* :func:`steps_per_second`: a step function run for a fixed time, as a rate.
* :func:`interleaved_medians`: several cases repeated in turn, so that machine noise hits
  every case alike; the samples and their medians.
* :func:`interleaved_times`: several calls timed round-robin (warm-up first, optional
  per-case budget, several calls per sample for short ones); :func:`summary` (median,
  min, max, quartiles of samples) and :func:`paired_ratios` (per-round ratios of two cases,
  their median and min-max), for a ratio with its spread.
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
    for _ in range(warmup):  # warm-up (and compilation, with torch.compile)
        fn()
    times: list[float] = []
    t_end = time.perf_counter() + min_seconds
    while len(times) < repeats or time.perf_counter() < t_end:
        times.append(_time_once(fn, device, cuda_timing))
        if sum(times) > budget_s:
            break
    return statistics.median(times)


def _time_once(fn: Callable[[], Any], device, cuda_timing: str = "wall", calls: int = 1) -> float:
    """Seconds per call of ``calls`` back-to-back calls of ``fn()`` (see :func:`median_time`
    for ``cuda_timing``)."""
    if device is not None and device.type == "cuda" and cuda_timing == "events":
        import torch

        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(calls):
            fn()
        end.record()
        torch.cuda.synchronize(device)
        return start.elapsed_time(end) / 1e3 / calls
    _cuda_sync(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    _cuda_sync(device)  # wall time of the finished work, on GPUs too
    return (time.perf_counter() - t0) / calls


def interleaved_times(
    cases: Mapping[Hashable, Callable[[], Any]],
    repeats: int,
    *,
    warmup: int = 1,
    device=None,
    cuda_timing: str = "wall",
    min_sample_s: float = 0.0,
    budget_s: Mapping[Hashable, float] | None = None,
) -> dict[Hashable, list[float]]:
    """Time every case once per round, ``repeats`` rounds, round-robin (so that machine noise
    -- another job, frequency changes -- hits every case alike); each case's samples in
    seconds per call.

    ``warmup``: untimed calls of every case first (also compilation, caches). A case faster
    than ``min_sample_s`` is called several times per sample (the count is fixed from the
    last warm-up call, the same in every round) and the sample is the mean. ``budget_s``:
    per case, stop sampling it (after at least one sample) once its samples sum past this;
    it then has fewer samples than the others. ``cuda_timing`` as in :func:`median_time`.
    """
    if cuda_timing not in ("wall", "events"):
        raise ValueError(f"cuda_timing must be 'wall' or 'events', got {cuda_timing!r}")
    device = _as_device(device)
    budget_s = dict(budget_s or {})
    calls: dict[Hashable, int] = {}
    for key, fn in cases.items():
        t = math.inf
        for _ in range(warmup):
            t = _time_once(fn, device, cuda_timing)
        calls[key] = 1 if not math.isfinite(t) or t <= 0 or t >= min_sample_s else math.ceil(min_sample_s / t)
    samples: dict[Hashable, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for key, fn in cases.items():
            if samples[key] and sum(samples[key]) * calls[key] > budget_s.get(key, math.inf):
                continue
            samples[key].append(_time_once(fn, device, cuda_timing, calls[key]))
    return samples


def _quantile(xs: Sequence[float], q: float) -> float:
    xs = sorted(xs)
    if len(xs) == 1:
        return xs[0]
    pos = q * (len(xs) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summary(samples: Sequence[float]) -> dict[str, float]:
    """Median, min, max and quartiles (linear interpolation) of ``samples``, and their count."""
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples),
            "q1": _quantile(samples, 0.25), "q3": _quantile(samples, 0.75), "n": len(samples)}


def paired_ratios(num: Sequence[float], den: Sequence[float]) -> dict[str, float]:
    """Per-round ratios ``num[i] / den[i]`` of two interleaved cases (over the rounds both
    have), as :func:`summary`: the ratio's median and spread."""
    return summary([a / b for a, b in zip(num, den)])


def spread_cell(stats: Mapping[str, float] | None, fmt: str = ".2f", scale: float = 1.0) -> str:
    """``median (min-max)`` of a :func:`summary`, for a table cell; ``-`` for ``None``."""
    if stats is None:
        return "-"
    m, lo, hi = (stats[k] * scale for k in ("median", "min", "max"))
    return f"{m:{fmt}} ({lo:{fmt}}-{hi:{fmt}})"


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
