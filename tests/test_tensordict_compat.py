"""The from_any fast path (gats_rl/_tensordict_compat.py): same results, no file search."""

import importlib.util
import subprocess
import sys

import torch
from tensordict import MemoryMappedTensor, TensorDict
from tensordict.base import TensorDictBase
from tensordict.nn import TensorDictModule

import gats_rl.models  # noqa: F401  (any subpackage installs the fast path)
from gats_rl import _tensordict_compat


def _count_find_spec(monkeypatch):
    calls = []
    real = importlib.util.find_spec

    def counting(name, *args, **kwargs):
        calls.append(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib.util, "find_spec", counting)
    return calls


def test_a_module_output_is_written_without_a_file_search(monkeypatch):
    module = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["y"])
    td = TensorDict(x=torch.randn(4, 3), batch_size=[4])
    calls = _count_find_spec(monkeypatch)
    out = module(td)
    assert calls == []
    torch.testing.assert_close(out["y"], module.module(td["x"]))


def test_from_any_returns_what_the_original_returns():
    original = TensorDictBase.__dict__["from_any"].__func__.__wrapped__
    t = torch.randn(2, 3)
    p = torch.nn.Parameter(torch.randn(2))
    assert TensorDict.from_any(t) is t and original(TensorDict, t) is t
    assert TensorDict.from_any(p) is p
    # anything else still goes through tensordict's own conversion
    nested = TensorDict.from_any({"a": torch.zeros(3), "b": {"c": torch.ones(3)}})
    assert isinstance(nested, TensorDictBase) and nested["b", "c"].sum() == 3
    # a tensor subclass takes the original path, and comes back unchanged from it too
    m = MemoryMappedTensor.from_tensor(torch.arange(4))
    assert TensorDict.from_any(m) is m


def test_install_is_idempotent_and_on_in_a_fresh_interpreter():
    before = TensorDictBase.__dict__["from_any"]
    _tensordict_compat.install()
    assert TensorDictBase.__dict__["from_any"] is before
    code = ("import gats_rl.planners; from tensordict.base import TensorDictBase; "
            "print(getattr(TensorDictBase.__dict__['from_any'].__func__, '_gats_rl_fast_path', False))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"
