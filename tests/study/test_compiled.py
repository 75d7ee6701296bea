"""``study.engine: compiled`` runs the table engine's study: its random draws are the table
engine's number for number (a block of 24-bit draws holds torch.rand's and randint(4)'s
values), its episodes are the same, its weights agree to float rounding, tied Dyna-Q draws
are broken by torch, its checkpoints resume bit for bit, and what it does not run is
refused by name (``auto`` then takes the table engine)."""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch

from gats_rl.config import load_config
from gats_rl.study import compiled as cc
from gats_rl.study.agents import parse_agents
from gats_rl.study.engines import check_study, run_agents

pytestmark = pytest.mark.skipif(not cc.HAS_NUMBA, reason="the compiled engine needs numba (the study extra)")

AGENTS = ["dqn", "gats-1", "gats-3", "gats-1+dyna", "gats-2+dyna"]
SMALL = ["study.steps=4000", "study.eval_every=1000", "updates.learning_starts=500",
         "updates.target_update_steps=1500", "logger.progress=false"]


def test_a_block_of_24_bit_draws_holds_the_numbers_torch_rand_and_randint_draw():
    # The table engine's draws, in its order: Dyna-Q's keys [n, S*A], the epsilon test [M],
    # the random action randint(4) [M], the replay's batch [M, B]; sizes past torch's
    # vectorised paths too.
    for n in (3, 64, 5000):
        g = torch.Generator().manual_seed(n)
        draws = [torch.rand(2, n, generator=g), torch.rand(n, generator=g), torch.randint(4, (n,), generator=g),
                 torch.rand(n, 7, generator=g)]
        raw = torch.randint(0, 2**24, (2 * n + n + n + 7 * n,), generator=torch.Generator().manual_seed(n),
                            dtype=torch.int32).long()
        parts = torch.split(raw, [2 * n, n, n, 7 * n])
        assert torch.equal(draws[0], (parts[0].float() * 2**-24).reshape(2, n))
        assert torch.equal(draws[1], parts[1].float() * 2**-24)
        assert torch.equal(draws[2], parts[2] % 4)
        assert torch.equal(draws[3], (parts[3].float() * 2**-24).reshape(n, 7))
    # The epsilon test compares in float32 (0.7 is above its float32 neighbour 0.69999999).
    assert not bool(torch.tensor([0.7], dtype=torch.float32) < 0.7)


def test_draws_per_block_counts_what_each_step_draws():
    rng = np.random.default_rng(0)
    for _ in range(200):
        first = int(rng.integers(1, 60))
        last = first + int(rng.integers(0, 60))
        starts, every = int(rng.integers(0, 80)), int(rng.integers(1, 7))
        want = sum(5 + (11 if t >= starts and t % every == 0 else 0) for t in range(first, last + 1))
        assert cc.draws_per_block(first, last, per_step=5, per_update=11, learning_starts=starts,
                                  update_every=every) == want


def test_the_top_keys_are_torch_topk_s_and_a_tie_among_them_is_flagged():
    rng = np.random.default_rng(1)
    out = np.zeros(4, np.int64)
    flagged = 0
    for trial in range(400):
        n = int(rng.integers(5, 60))
        high = 2**24 if trial % 2 else 12  # (few values: ties)
        raw = rng.integers(0, high, n + 3).astype(np.int32)
        blocked = rng.random(n) < 0.3
        blocked[:5] = False  # (at least 5 candidates)
        ok = cc._top_keys(raw, 3, blocked, 4, out)
        keys = torch.from_numpy(raw[3:].astype(np.float32)) * 2.0**-24
        keys[torch.from_numpy(blocked)] = -1.0
        values = keys.topk(5).values
        tied = bool((values[:4] == values[1:5]).any())
        assert ok == (not tied), trial
        if ok:
            assert out.tolist() == keys.topk(4).indices.tolist(), trial
        flagged += not ok
    assert flagged > 20
    # leaf_draw_by_torch: torch's own draw from the same numbers and mask.
    raw = rng.integers(0, 8, 2 * 30).astype(np.int32)
    blocked = torch.from_numpy(rng.random((3, 30)) < 0.2)
    rows = torch.tensor([2, 0])
    keys = torch.from_numpy(raw.astype(np.float32)).reshape(2, 30) * 2.0**-24
    keys.masked_fill_(blocked[rows], -1.0)
    assert torch.equal(torch.from_numpy(cc.leaf_draw_by_torch(raw, 0, blocked, rows, 4)), keys.topk(4, -1).indices)


def _assert_same_study(table, compiled, atol=1e-4, rtol=0.0):
    for a, b in zip(table, compiled, strict=True):
        assert (a["engine"], b["engine"]) == ("table", "compiled")
        assert a["episodes"] == b["episodes"], a["agent"]
        assert a["last_move_explored"] == b["last_move_explored"], a["agent"]
        for (sa, pa, va), (sb, pb, vb) in zip(a["snapshots"], b["snapshots"], strict=True):
            assert sa == sb and torch.equal(va, vb), a["agent"]  # (the same cells visited)
            for key in pa.keys(True, True):
                torch.testing.assert_close(pa.get(key), pb.get(key), atol=atol, rtol=rtol)
        for key in a["params"].keys(True, True):
            torch.testing.assert_close(a["params"].get(key), b["params"].get(key), atol=atol, rtol=rtol)
        for (sa, qa, pa), (sb, qb, pb) in zip(a["errors"], b["errors"], strict=True):
            assert sa == sb
            np.testing.assert_allclose(qa, qb, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(pa, pb, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("extra,rtol", [
    ([], 0.0),
    # the notebook's learner keys, a ring smaller than the run, no momentum, rewards on departure
    # (the summed loss's 64x larger steps amplify the rounding: up to 2e-3 of a weight here)
    (["study.form.loss_reduction=sum", "study.form.target_init=independent", "buffer.size=700", "optim.momentum=0",
      "env.goldfish.reward_on=departure"], 5e-3),
])
def test_the_compiled_engine_runs_the_table_engine_s_study(extra, rtol):
    cfg = load_config("goldfish_study", SMALL + extra)
    agents = parse_agents(AGENTS)
    table = run_agents(agents, cfg, [0, 1], progress=False, engine="table")
    compiled = run_agents(agents, cfg, [0, 1], progress=False, engine="compiled")
    _assert_same_study(table, compiled, rtol=rtol)
    # (not the table engine's to the bit: the network sums in another order)
    assert any(not torch.equal(a["params"].get(k), b["params"].get(k))
               for a, b in zip(table, compiled) for k in a["params"].keys(True, True))


def test_tied_dyna_draws_are_broken_by_torch_as_in_the_table_engine(monkeypatch):
    # Draws with 10 bits (8 high, the 2 that randint(4) reads): Dyna-Q's top keys tie in most
    # steps. Both engines read the same coarse numbers, from the same generator, in order.
    randint = torch.randint

    def coarse(x):
        return x & 0xFF0003

    def fake_rand(*size, generator=None):
        shape = size[0] if len(size) == 1 and not isinstance(size[0], int) else size
        return coarse(randint(0, 2**24, tuple(shape), generator=generator)).float() * 2**-24

    def fake_randint(*args, generator=None, dtype=None, out=None):
        if args[:2] == (0, 2**24):  # (the compiled engine's block)
            return out.copy_(coarse(randint(*args, generator=generator, dtype=dtype, out=out)))
        high, size = args
        return coarse(randint(0, 2**24, tuple(size), generator=generator)) % high

    cfg = load_config("goldfish_study", ["study.steps=2500", "study.eval_every=500", "updates.learning_starts=300",
                                         "updates.target_update_steps=1000", "logger.progress=false"])
    agents = parse_agents(["gats-1+dyna", "gats-2+dyna", "gats-1"])
    monkeypatch.setattr(torch, "rand", fake_rand)
    monkeypatch.setattr(torch, "randint", fake_randint)
    table = run_agents(agents, cfg, [0, 1], progress=False, engine="table")
    compiled = run_agents(agents, cfg, [0, 1], progress=False, engine="compiled")
    assert compiled[0]["tied_draws"] > 100
    _assert_same_study(table, compiled)


def test_a_compiled_checkpoint_resumes_to_the_uninterrupted_run_bit_for_bit():
    cfg = load_config("goldfish_study", SMALL + ["study.checkpoint_every=1000"])
    agents = parse_agents(["dqn", "gats-2", "gats-1+dyna"])
    states = []
    ref = run_agents(agents, cfg, [0, 1], progress=False, engine="compiled",
                     checkpoint=lambda s: states.append(copy.deepcopy(s)))
    assert [s["step"] for s in states] == [1000, 2000, 3000, 4000]
    assert all(s["engine"] == "compiled" for s in states)
    for state in states[:2]:
        buf = io.BytesIO()
        torch.save(state, buf)
        buf.seek(0)
        res = run_agents(agents, cfg, [0, 1], progress=False, engine="compiled",
                         resume=torch.load(buf, weights_only=True))
        for a, b in zip(ref, res, strict=True):
            assert a["episodes"] == b["episodes"] and a["errors"] == b["errors"]
            assert all(torch.equal(a["params"].get(k), b["params"].get(k)) for k in a["params"].keys(True, True))
    with pytest.raises(ValueError, match="engine 'compiled'.*engine 'table'"):
        run_agents(agents, cfg, [0, 1], progress=False, engine="table", resume=states[0])
    damaged = copy.deepcopy(states[0])
    damaged["loop"]["idx"][1] = 100  # (a cell row past the grid's 100: the kernels would index with it unchecked)
    with pytest.raises(ValueError, match="out of range"):
        run_agents(agents, cfg, [0, 1], progress=False, engine="compiled", resume=damaged)


@pytest.mark.parametrize("override,agents,match", [
    (["study.form.replay=notebook"], ["dqn"], "study.form.replay: 'aligned' only"),
    (["study.form.tie_break=random"], ["dqn"], "study.form.tie_break: 'first' only"),
    ([], ["uct-8-d3"], "full-tree agents only"),
    (["dyna.num=null"], ["gats-1+dyna"], "dyna.num: null"),
    (["dyna.strategy=geometric"], ["gats-1+dyna"], "dyna.strategy 'geometric'"),
    (["dyna.num=401"], ["gats-1+dyna"], "dyna.num must be at most the grid's 400 transitions, got 401"),
    (["network.num_cells=[16,16]"], ["dqn"], r"one-hidden-layer MLP, got network.num_cells: \[16, 16\]"),
    (["optim.name=adam"], ["dqn"], "optim.name: sgd only"),
    (["loss.double_dqn=true"], ["dqn"], "double_dqn"),
    (["study.dtype=float64"], ["dqn"], "study.dtype: float32 only"),
])
def test_what_the_compiled_engine_does_not_run_is_refused_and_auto_takes_the_table_engine(override, agents, match):
    cfg = load_config("goldfish_study", SMALL + override)
    parsed = parse_agents(agents)
    with pytest.raises(ValueError, match=match):
        check_study(parsed, cfg, "compiled")
    if "geometric" not in str(override):  # (which the table engine refuses too: study.engine: tree runs it)
        assert check_study(parsed, cfg, "auto") == "table"
    assert check_study(parse_agents(AGENTS), load_config("goldfish_study", SMALL), "auto") == "compiled"


@pytest.mark.parametrize("momentum", [0.9, 0.0])
def test_a_compiled_checkpoint_holds_the_learner_state_the_table_engine_s_does(momentum):
    cfg = load_config("goldfish_study", ["study.steps=1200", "study.eval_every=0", "updates.learning_starts=500",
                                         f"optim.momentum={momentum}", "logger.progress=false"])
    agents = parse_agents(["dqn", "gats-1+dyna"])
    saved = {}
    for engine in ("table", "compiled"):
        run_agents(agents, cfg, [0], progress=False, engine=engine, checkpoint=lambda s, e=engine: saved.__setitem__(e, s))
    table, compiled = (saved[e]["setup"]["learner"] for e in ("table", "compiled"))
    assert (table["momentum"] is None) == (compiled["momentum"] is None) == (momentum == 0)
    if momentum:
        for a, b in zip(table["momentum"], compiled["momentum"], strict=True):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0)  # (momentum: sums of gradients)
    for key in table["target"]:
        torch.testing.assert_close(table["target"][key], compiled["target"][key], atol=1e-6, rtol=0)
    assert torch.equal(saved["table"]["replay"]["rows"], saved["compiled"]["replay"]["rows"])
    assert all(torch.equal(saved["table"]["loop"][k], saved["compiled"]["loop"][k]) for k in saved["table"]["loop"])
