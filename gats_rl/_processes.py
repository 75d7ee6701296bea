"""Child processes that never outlive their parent.

Light on purpose (standard library only): a spawned child imports this module first, so
that its watchdog runs before the child's heavy imports (torch, torchrl), and a parent
killed while its children are still importing leaves no orphan either."""

from __future__ import annotations

import importlib
import os
import threading
import time

__all__ = ["exit_with_parent", "run_as_child"]


def exit_with_parent(parent: int, every: float = 0.5) -> None:
    """Start a daemon thread that ends this process (``os._exit(1)``) within ``every``
    seconds of its parent ``parent`` being gone (it is then re-parented)."""

    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(every)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def run_as_child(parent: int, target: str, *args):
    """The target of a spawned ``multiprocessing.Process``: starts :func:`exit_with_parent`,
    then imports ``target`` (``"package.module:function"``) and calls it with ``args``.
    Pass arguments that import nothing heavy when unpickled (plain data, or bytes)."""
    exit_with_parent(parent)
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)(*args)
