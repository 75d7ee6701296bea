"""Two Goldfish study folders hold the same results: ``errors.csv``, ``curves.csv``,
``summary.json`` (but its wall times and ``study.checkpoint_every``), ``table.md`` (but its
wall-time column) and every value of ``snapshots.pt``. Used for issue 29's kill-and-resume
of the paper-length study (docs/reliability.md)::

    python tools/compare_study_runs.py RESUMED REFERENCE

Exit status 0 when all are identical, 1 otherwise.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("wall_s", "checkpoint_every")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _table(path: Path) -> list[str]:
    return [line.rsplit("|", 2)[0] for line in (path / "table.md").read_text().splitlines()]


def compare(a: Path, b: Path) -> bool:
    ok = True
    for name in ("errors.csv", "curves.csv"):
        same = (a / name).read_bytes() == (b / name).read_bytes()
        print(f"{name}: {'identical' if same else 'DIFFERENT'}")
        ok &= same
    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (a, b))
    same = _strip(sa) == _strip(sb)
    print(f"summary.json (but wall times and study.checkpoint_every): {'identical' if same else 'DIFFERENT'}")
    ok &= same
    same = _table(a) == _table(b)
    print(f"table.md (but its wall-time column): {'identical' if same else 'DIFFERENT'}")
    ok &= same
    pa, pb = (torch.load(p / "snapshots.pt", weights_only=True) for p in (a, b))
    n, same = 0, pa.keys() == pb.keys()
    for agent in pb:
        for key, value in pb[agent].items():
            if key not in pa.get(agent, {}) or not torch.equal(pa[agent][key], value):
                print("snapshot differs:", agent, key)
                same = False
            n += value.numel()
    print(f"snapshots.pt: {len(pb)} agents, {n:,} values (weights and visit counts at every eval step): "
          f"{'identical' if same else 'DIFFERENT'}")
    ok &= same
    print(f"wall: {round(sa['wall_s'])} s against {round(sb['wall_s'])} s")
    print("ALL IDENTICAL" if ok else "DIFFERENCES")
    return ok


if __name__ == "__main__":
    sys.exit(0 if compare(Path(sys.argv[1]), Path(sys.argv[2])) else 1)
