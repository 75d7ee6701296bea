"""Compares two output folders of ``tools/same_runs.sh`` file by file: every CSV (the
runs' episode and eval returns, every logged scalar, the study's returns and errors)
byte for byte, and every tensor of each ``checkpoint.pt`` (the weights, optimiser and
target states; loaded with ``weights_only=True``). Wall-clock logs (``train/fps``,
``time/*``) are left out. Exit status 1 when anything differs.

    python tools/compare_runs.py BEFORE AFTER
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

WALL_CLOCK = ("fps.csv", "/time/")


def tensors(obj, prefix=""):
    """Every tensor of a nested checkpoint, by its dotted path."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from tensors(v, f"{prefix}[{i}]")


def main(before: Path, after: Path) -> int:
    bad, same = [], 0
    jobs = sorted(d.name for d in after.iterdir() if d.is_dir() and (before / d.name).is_dir() and d.name != "gdm_data")
    print(f"jobs compared: {jobs}")
    csvs = sorted(p.relative_to(before) for job in jobs for p in (before / job).rglob("*.csv"))
    for rel in csvs:
        if any(w in "/" + str(rel) for w in WALL_CLOCK):
            continue
        other = after / rel
        if not other.exists():
            bad.append(f"{rel}: missing after")
        elif other.read_bytes() != (before / rel).read_bytes():
            bad.append(f"{rel}: differs")
        else:
            same += 1
    extra = sorted(str(p.relative_to(after)) for job in jobs for p in (after / job).rglob("*.csv")
                   if not (before / p.relative_to(after)).exists())
    for ckpt in sorted(c for job in jobs for c in (before / job).rglob("checkpoint.pt")):
        rel = ckpt.relative_to(before)
        a = dict(tensors(torch.load(ckpt, weights_only=True)))
        b = dict(tensors(torch.load(after / rel, weights_only=True)))
        missing = sorted(set(a) ^ set(b))
        if missing:
            bad.append(f"{rel}: tensors only on one side: {missing[:5]}")
        diff = [k for k in sorted(set(a) & set(b)) if not torch.equal(a[k], b[k])]
        if diff:
            bad.append(f"{rel}: {len(diff)} of {len(a)} tensors differ: {diff[:5]}")
        else:
            same += 1
            print(f"{rel}: all {len(a)} tensors equal")
    print(f"{same} files equal ({len(csvs)} CSVs before)" + (f"; CSVs only after: {extra}" if extra else ""))
    for line in bad:
        print("DIFF", line)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
