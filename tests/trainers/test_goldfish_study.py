"""The Goldfish study runner: agents, outputs, exact repeats, the CLI."""

from __future__ import annotations

import pytest

from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.trainers.goldfish_study import parse_agents, run_study


def test_parse_agents():
    agents = parse_agents(["dqn", "gats-2", "GATS-1+dyna"])
    assert [(a.name, a.depth, a.dyna) for a in agents] == [("DQN", 0, False), ("GATS-2", 2, False), ("GATS-1+Dyna", 1, True)]
    with pytest.raises(ValueError, match="unknown agent 'mcts-2'"):
        parse_agents(["mcts-2"])
    with pytest.raises(ValueError, match="Dyna-Q needs a tree"):
        parse_agents(["dqn+dyna"])


TINY = ["study.steps=1200", "study.seeds=2", "study.agents=[dqn, gats-2, gats-1+dyna]", "updates.learning_starts=200",
        "study.eval_every=600", "updates.target_update_steps=300", "env.goldfish.width=4", "env.goldfish.height=4", "env.goldfish.bucket=[3,0]"]


def test_study_writes_curves_table_and_csv_and_repeats_exactly(tmp_path):
    cfg = load_config("goldfish_study_quick", TINY)
    a = run_study(cfg, tmp_path / "a", progress=False)
    for name in ("returns.csv", "errors.csv", "returns.png", "errors.png", "table.md", "summary.json"):
        assert (tmp_path / "a" / name).stat().st_size > 0, name
    table = (tmp_path / "a" / "table.md").read_text()
    assert [line.split("|")[1].strip() for line in table.splitlines()[2:5]] == ["DQN", "GATS-2", "GATS-1+Dyna"]
    rows = (tmp_path / "a" / "returns.csv").read_text().splitlines()
    assert rows[0] == "agent,seed,episode,step,return" and len(rows) > 20
    # the errors: measured planner error within Proposition 1's bound gamma^H e_Q (exact model)
    for res in a["results"]:
        for _, e_q, e_plan in res["errors"]:
            for eq, ep in zip(e_q, e_plan):
                assert ep <= 0.99 ** res["depth"] * eq + 1e-4
    b = run_study(cfg, tmp_path / "b", progress=False)
    assert (tmp_path / "b" / "returns.csv").read_text() == (tmp_path / "a" / "returns.csv").read_text()
    assert b["summary"]["agents"][0]["last_10pct"] == a["summary"]["agents"][0]["last_10pct"]


def test_cli_goldfish_quick(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["goldfish", "updates.learning_starts=200", "study.eval_every=0", "--out", str(out), "--steps", "600", "--seeds", "1",
                 "--depths", "0", "1"]) == 0
    printed = capsys.readouterr().out
    assert "returns.png" in printed and (out / "table.md").exists()
    assert main(["goldfish", "--depths", "-1"]) == 2
