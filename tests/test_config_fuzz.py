"""Property: whatever overrides or preset file a user gives, loading them ends in exit 0
(the resolved config) or exit 2 (a message), fast, and never in a traceback. The inputs
mix real keys and values of the presets with wrong types, unknown keys, odd YAML
(tags, aliases, deep nesting) and random text."""

from __future__ import annotations

import contextlib
import io
import time

import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from gats_rl.cli import main  # noqa: E402
from gats_rl.config import load_config  # noqa: E402


def _dotted(node, prefix=""):
    for k, v in node.items():
        if isinstance(v, dict):
            yield from _dotted(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


KEYS = sorted({*_dotted(load_config("dqn_goldfish")), *_dotted(load_config("goldfish_study"))})
ODD = ["!!python/object/apply:os.system ['touch /tmp/gats_rl_fuzz_pwned']", "&a [*a, *a]", "[" * 200 + "]" * 200,
       "{a: 1, a: 2}", ".inf", "-.nan", "1e400", "null", "~", "''", "[]", "{}", "0x1F", "1_000", "yes", "no",
       "2026-12-22", "!!binary aGVsbG8=", "*undefined", "\t", "a: b: c", "- 1\n- 2", "'unterminated", "\x00", "é"]
scalars = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                    st.none(), st.text(max_size=12))
values = st.one_of(st.sampled_from(ODD), scalars.map(lambda v: yaml.safe_dump(v).removesuffix("\n...\n").strip()),
                   st.lists(scalars, max_size=4).map(lambda v: yaml.safe_dump(v, default_flow_style=True).strip()),
                   st.text(max_size=30))
# Mostly real keys (a bad first override hides the rest), each now and then misspelt,
# '+'-prefixed or replaced by text; and now and then an item that is not key=value at all.
keys = st.sampled_from(KEYS).flatmap(lambda k: st.sampled_from([k] * 8 + [k + "x", "+" + k, k.split(".")[0]]))
overrides = st.lists(st.one_of(st.tuples(keys, values).map(lambda kv: f"{kv[0]}={kv[1]}"),
                               st.tuples(keys, values).map(lambda kv: f"{kv[0]}={kv[1]}"),
                               st.tuples(keys, values).map(lambda kv: f"{kv[0]}={kv[1]}"),
                               st.text(max_size=20)), min_size=1, max_size=3)


def _run(argv) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exit_:  # argparse's own usage errors: exit 2 with its message
            code = exit_.code
    assert time.perf_counter() - t0 < 5.0, argv
    return code, err.getvalue()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides)
def test_any_overrides_end_in_exit_0_or_2(items):
    code, err = _run(["dqn", "--print-config", *items])
    assert code in (0, 2), (items, err)
    assert code == 0 or "error" in err, (items, err)


def _nested(depth):
    return st.recursive(st.one_of(scalars, st.sampled_from(ODD)),
                        lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                st.dictionaries(st.sampled_from([*KEYS, "optim", "env", "lrr"]),
                                                                inner, max_size=3)),
                        max_leaves=depth)


presets = st.one_of(
    # A real preset's dotted keys set to random values, as a YAML mapping.
    st.dictionaries(st.sampled_from(KEYS), st.one_of(scalars, _nested(6)), max_size=5).map(
        lambda d: yaml.safe_dump(_undot(d))),
    st.sampled_from(ODD), st.text(max_size=200),
    st.sampled_from(["defaults: [dqn_goldfish]\n", "defaults: [nowhere]\n", "defaults: [{a: b}]\n"]).flatmap(
        lambda head: st.dictionaries(st.sampled_from(KEYS), scalars, max_size=3).map(
            lambda d: head + yaml.safe_dump(_undot(d)))),
)


def _undot(flat: dict) -> dict:
    out: dict = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                break
            node = nxt
        else:
            node[parts[-1]] = value
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(presets)
def test_any_preset_file_ends_in_exit_0_or_2(tmp_path, text):
    path = tmp_path / "mine.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    code, err = _run(["dqn", "--preset", str(path), "--print-config"])
    assert code in (0, 2), (text, err)
    assert code == 0 or "error" in err, (text, err)
