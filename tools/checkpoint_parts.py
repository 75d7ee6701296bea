"""Split a checkpoint into parts under a size limit, and join them back, to the bit.

The device machines return files of at most 16 MiB; a Pong GDM export (generator + RP in
float32) is about 24 MB. ``split`` writes ``PREFIX.part-<i>-of-<n>.pt`` files (each a
``weights_only`` dict: a flat ``{path: tensor}`` of some entries, and, in part 0, the
checkpoint with every tensor replaced by a placeholder); ``join`` rebuilds the checkpoint
and checks that every tensor came back.

    python tools/checkpoint_parts.py split RUN/checkpoint.pt --max-mb 15 --out-prefix OUT/gdm
    python tools/checkpoint_parts.py join OUT/gdm --out docs/results/gdm_pong_source/checkpoint.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gats_rl.checkpoint import atomic_save, load_checkpoint  # noqa: E402

_HOLE = "__tensor__"
_TUPLE = "__tuple__"  # (a tuple's place in the skeleton, so that it joins back a tuple, not a list)


def _flatten(obj, prefix="", flat=None):
    """``(skeleton, {path: tensor})``: the object with each tensor replaced by its path. Two
    tensors on one path (a key holding ``/``, or ``0`` beside ``"0"``) are refused."""
    flat = {} if flat is None else flat
    if isinstance(obj, torch.Tensor):
        if prefix in flat:
            raise ValueError(f"two tensors of the checkpoint have the path {prefix!r} (a key holding '/', "
                             f"or an int key beside the same number as a string)")
        flat[prefix] = obj
        return {_HOLE: prefix}, flat
    if isinstance(obj, dict):
        if set(obj) in ({_HOLE}, {_TUPLE}):
            raise ValueError(f"the checkpoint holds a dict keyed only {sorted(obj)} at {prefix!r}: that is the skeleton's marker")
        return {k: _flatten(v, f"{prefix}/{k}", flat)[0] for k, v in obj.items()}, flat
    if isinstance(obj, (list, tuple)):
        skel = [_flatten(v, f"{prefix}/{i}", flat)[0] for i, v in enumerate(obj)]
        return ({_TUPLE: skel} if isinstance(obj, tuple) else skel), flat
    return obj, flat


def _fill(skel, flat):
    if isinstance(skel, dict):
        if set(skel) == {_HOLE}:
            return flat.pop(skel[_HOLE])
        if set(skel) == {_TUPLE}:
            return tuple(_fill(v, flat) for v in skel[_TUPLE])
        return {k: _fill(v, flat) for k, v in skel.items()}
    if isinstance(skel, list):
        return [_fill(v, flat) for v in skel]
    return skel


def split(path: Path, max_mb: float, prefix: Path) -> list[Path]:
    skel, flat = _flatten(load_checkpoint(path))
    limit = int(max_mb * 2**20)
    parts, size = [{}], 0
    for key, t in flat.items():
        n = t.numel() * t.element_size()
        if n > limit:
            raise ValueError(f"{key} alone is {n / 2**20:.1f} MiB, over --max-mb {max_mb}")
        if size + n > limit and parts[-1]:
            parts.append({})
            size = 0
        parts[-1][key] = t.clone()  # (its own storage: a view would save the whole tensor it views)
        size += n
    stale = set(_part_files(prefix))
    out = []
    for i, entries in enumerate(parts):
        p = prefix.parent / f"{prefix.name}.part-{i}-of-{len(parts)}.pt"
        atomic_save({"part": i, "of": len(parts), "entries": entries, **({"skeleton": skel} if i == 0 else {})}, p)
        out.append(p)
    for f in stale - set(out):  # (an earlier split's parts: join would refuse the mix)
        f.unlink()
    return out


def _part_files(prefix: Path) -> list[Path]:
    return sorted(prefix.parent.glob(f"{prefix.name}.part-*-of-*.pt"))


def join(prefix: Path, out: Path) -> Path:
    files = _part_files(prefix)
    if not files:
        raise ValueError(f"no parts {prefix.name}.part-*-of-*.pt in {prefix.parent}")
    parts = [load_checkpoint(f) for f in files]
    n = parts[0]["of"]
    if sorted(p["part"] for p in parts) != list(range(n)) or any(p["of"] != n for p in parts):
        raise ValueError(f"parts {[f.name for f in files]} are not the {n} parts of one checkpoint")
    flat = {k: v for p in parts for k, v in p["entries"].items()}
    skel = next(p["skeleton"] for p in parts if p["part"] == 0)
    state = _fill(skel, flat)
    if flat:
        raise ValueError(f"the parts hold tensors the checkpoint does not name: {sorted(flat)[:5]}")
    atomic_save(state, out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("split")
    s.add_argument("checkpoint", type=Path)
    s.add_argument("--max-mb", type=float, default=15.0)
    s.add_argument("--out-prefix", type=Path, required=True)
    j = sub.add_parser("join")
    j.add_argument("prefix", type=Path)
    j.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.cmd == "split":
        for p in split(args.checkpoint, args.max_mb, args.out_prefix):
            print(f"{p} ({p.stat().st_size / 2**20:.1f} MiB)")
    else:
        print(join(args.prefix, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
