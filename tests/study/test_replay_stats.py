"""tools/goldfish_replay_stats.py against a brute force: a small study's memories read
back from its checkpoints, each stored (cell, action) decoded and stepped by the layout's
own transition."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from gats_rl.checkpoint import load_checkpoint
from gats_rl.config import load_config
from gats_rl.envs.factory import goldfish_layout
from gats_rl.study import run_study

_spec = importlib.util.spec_from_file_location(
    "goldfish_replay_stats", Path(__file__).resolve().parents[2] / "tools" / "goldfish_replay_stats.py")
stats_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stats_tool)


def _small_study(tmp_path_factory, extra=()):
    cfg = load_config("goldfish_study", ["study.agents=[dqn, gats-2]", "study.seeds=2", "study.steps=1500",
                                         "study.eval_every=500", "updates.learning_starts=500", "logger.progress=false",
                                         "study.workers=1", *extra])
    run = tmp_path_factory.mktemp("replay_stats") / "run"
    run_study(cfg, run)
    return cfg, run


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """One small study (DQN and GATS-2, 2 seeds, 1,500 steps) the tests read."""
    return _small_study(tmp_path_factory)


@pytest.fixture(scope="module")
def small_double_study(tmp_path_factory):
    """The same with Double DQN's target (loss.double_dqn)."""
    return _small_study(tmp_path_factory, ["loss.double_dqn=true"])


def test_memory_stats_equal_a_brute_force_over_the_stored_transitions(small_study):
    cfg, run = small_study
    got = stats_tool.memory_stats(run)
    assert [a["agent"] for a in got] == ["DQN", "GATS-2"]
    layout = goldfish_layout(cfg["env"]["goldfish"], float(cfg["loss"]["gamma"]))
    cells, A = layout.all_cells(), len(layout.action_order)
    state = load_checkpoint(run / "checkpoints" / "group-0.pt")
    rows, sizes = state["replay"]["rows"].long(), state["replay"]["size"].tolist()
    start = 0
    for m, n in enumerate(sizes):
        r = rows[start:start + n]
        start += n
        pos, act = cells[r // A], r % A
        nxt, _, term = layout.transition(pos, act)
        loops = ((nxt == pos).all(-1) & ~term).float().mean().item()
        top = torch.bincount(r // A, minlength=cells.shape[0]).max().item() / n
        seed = got[m // 2]["seeds"][m % 2]
        assert seed["stored"] == n == 1500  # (this memory keeps every step)
        assert seed["self_loop"] == pytest.approx(loops) and seed["top_cell"] == pytest.approx(top)
        assert seed["terminal"] == pytest.approx(term.float().mean().item())
        assert seed["cells"] == torch.unique(r // A).numel() and seed["e_q"] > 0
    assert "| GATS-2 |" in stats_tool.table(got)


def _mlp(weights):
    """A member's 2-50-4 MLP on the raw (x, y), written out: position -> Q as a list."""
    w1, b1, w2, b2 = weights

    def forward(position):
        return (torch.relu(position.double() @ w1.T + b1) @ w2.T + b2).tolist()
    return forward


def _brute_xi(layout, q_of, pos, depth, gamma):
    """Xi of the depth-``depth`` full tree at ``pos``, by recursion on the layout's own
    transition (depth 0: Q itself)."""
    if depth == 0:
        return q_of(pos)
    out = []
    for a in range(4):
        nxt, reward, term = layout.transition(pos.unsqueeze(0), torch.tensor([a]))
        value = float(reward[0])
        if not bool(term[0]):
            value += gamma * max(_brute_xi(layout, q_of, nxt[0], depth - 1, gamma)) if depth > 1 else \
                gamma * max(q_of(nxt[0]))
        out.append(value)
    return out


@pytest.mark.parametrize("study", ["small_study", "small_double_study"])
def test_bootstrap_stats_equal_a_brute_force_with_the_checkpoint_q_and_planner(study, request):
    cfg, run = request.getfixturevalue(study)
    double = bool(cfg["loss"]["double_dqn"])
    assert cfg["env"]["goldfish"]["observation"] == "raw"  # (the Q network reads (x, y) as floats)
    got = stats_tool.memory_stats(run, rare=0.01)
    gamma = float(cfg["loss"]["gamma"])
    layout = goldfish_layout(cfg["env"]["goldfish"], gamma)
    cells, A = layout.all_cells(), 4
    q_star = layout.q_star(gamma)
    state = load_checkpoint(run / "checkpoints" / "group-0.pt")
    params, target = state["setup"]["params"], state["setup"]["learner"]["target"]
    rows, sizes = state["replay"]["rows"].long(), state["replay"]["size"].tolist()
    start = 0
    for m, n in enumerate(sizes):
        w1, b1, w2, b2 = (params[k][m].double() for k in ("0.weight", "0.bias", "2.weight", "2.bias"))

        q_of = _mlp((w1, b1, w2, b2))
        q_target = _mlp([target[k][m].double() for k in ("0.weight", "0.bias", "2.weight", "2.bias")])

        depth = 0 if m < 2 else 2
        r = rows[start:start + n]
        start += n
        pair_counts = torch.bincount(r, minlength=cells.shape[0] * A)
        off, rare, boot_err, stored_err, live = 0, 0, 0.0, 0.0, 0
        for row in r.tolist():
            pos, act = cells[row // A], row % A
            stored_err += q_of(pos)[act] - float(q_star[pos[0], pos[1], act])
            nxt, _, term = layout.transition(pos.unsqueeze(0), torch.tensor([act]))
            if bool(term[0]):
                continue
            live += 1
            t_next = q_target(nxt[0])  # the target's value; its action: the target net's first best
            chooser = q_of(nxt[0]) if double else t_next  # (Double DQN: the online net's)
            b = max(range(A), key=lambda i: (chooser[i], -i))
            xi = _brute_xi(layout, q_of, nxt[0], depth, gamma)
            plan = max(range(A), key=lambda i: (xi[i], -i))
            off += b != plan
            pair = int(layout.cell_index(nxt[0])) * A + b
            rare += int(pair_counts[pair]) < 0.01 * n
            boot_err += t_next[b] - float(q_star[nxt[0, 0], nxt[0, 1], b])
        seed = got[m // 2]["seeds"][m % 2]
        assert seed["off_plan"] == pytest.approx(off / live)
        assert seed["rare"] == pytest.approx(rare / live)
        assert seed["boot_err"] == pytest.approx(boot_err / live, rel=1e-4, abs=1e-4)
        assert seed["stored_err"] == pytest.approx(stored_err / n, rel=1e-4, abs=1e-4)
        assert seed["seed"] == [0, 1][m % 2]
    assert torch.equal(target["0.weight"], params["0.weight"]) is False  # (the target lags: a test of which net is read)
    assert "| off-plan bootstrap |" in stats_tool.table(got) and "| GATS-2 | 1 |" in stats_tool.seed_table(got)
