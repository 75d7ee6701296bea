"""A fast path for tensordict 0.14's ``TensorDictBase.from_any`` on plain tensors.

``TensorDictModule._write_to_tensordict`` passes every output tensor through
``TensorDict.from_any``. For a tensor, ``from_any`` falls through every type check and
returns the tensor unchanged, but only after ``importlib.util.find_spec("pandas")``, a
search of ``sys.path`` on the file system: about 50-60 us per output on this project's
2-core VMs, on every call of every ``TensorDictModule`` (tensordict 0.14.3; the check came
with its pandas support). Skipping it made the DQN trainer's acting policy at one env 1.16x
and the depth-1 Goldfish planner policy 1.05x faster (``benchmarks/tensordict_fast_path.py``,
``docs/benchmarks.md``, "tensordict's per-output cost").

:func:`install` wraps ``from_any`` so that ``torch.Tensor`` and ``nn.Parameter``
(exactly those types, not subclasses) return at once, as the original returns them;
everything else goes to the original. Importing this module installs it, and every
``gats_rl`` subpackage imports it first; it is idempotent. Written by hand because
tensordict has no switch for it; drop it once tensordict checks tensors first.
"""

from __future__ import annotations

import torch
from tensordict.base import TensorDictBase

_PLAIN = (torch.Tensor, torch.nn.Parameter)


def install() -> None:
    """Route ``TensorDictBase.from_any`` of a plain tensor past its file-system check."""
    method = TensorDictBase.__dict__.get("from_any")
    if not isinstance(method, classmethod):  # another tensordict layout: leave it alone
        return
    current = method.__func__
    if getattr(current, "_gats_rl_fast_path", False):
        return

    def from_any(cls, obj, *args, **kwargs):
        if type(obj) in _PLAIN:
            return obj
        return current(cls, obj, *args, **kwargs)

    from_any._gats_rl_fast_path = True
    from_any.__doc__ = current.__doc__
    from_any.__wrapped__ = current
    TensorDictBase.from_any = classmethod(from_any)


install()
