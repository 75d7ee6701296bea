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
    assert "depths must be >= 0 (>= 1 with Dyna-Q), got [-1]" in capsys.readouterr().err


def test_the_study_feeds_each_dyna_member_its_own_generated_transitions_of_the_true_model(monkeypatch):
    """GATS-2 and GATS-2+Dyna side by side: every step, each Dyna member's memory gets
    ``dyna.num`` generated transitions from its own tree, each a true transition of the
    Goldfish model; the plain GATS members get none."""
    import torch

    import gats_rl.trainers.goldfish_study as study
    from gats_rl.envs import GoldfishEnv
    from gats_rl.envs.factory import goldfish_layout

    calls = []

    class RecordingReplay(study.EnsembleReplay):
        def add(self, member, rows):
            calls.append((member.clone(), rows.clone()))
            super().add(member, rows)

    monkeypatch.setattr(study, "EnsembleReplay", RecordingReplay)
    cfg = load_config("goldfish_study_quick", ["study.steps=200", "updates.learning_starts=100000", "study.eval_every=0",
                                               "env.goldfish.width=4", "env.goldfish.height=4",
                                               "env.goldfish.bucket=[3,0]", "dyna.num=3"])
    agents = parse_agents(["gats-2", "gats-2+dyna"])
    study.run_agents(agents, cfg, seeds=[0, 1], progress=False)
    M = 4  # 2 agents x 2 seeds; members 2 and 3 are the Dyna agent's
    real = [(m, r) for m, r in calls if m.numel() == M and torch.equal(m, torch.arange(M))]
    generated = [(m, r) for m, r in calls if not (m.numel() == M and torch.equal(m, torch.arange(M)))]
    assert len(real) == 200 and len(generated) == 200  # one generated batch before each real step
    layout = goldfish_layout(cfg["env"]["goldfish"], cfg["loss"]["gamma"])
    env = GoldfishEnv(layout)
    for member, rows in generated:
        assert set(member.tolist()) <= {2, 3}
        assert [int((member == k).sum()) for k in (2, 3)] == [3, 3]  # dyna.num per Dyna member
        pos = (rows["observation"] * env._scale).round().long()
        nxt, reward, terminated = env.transition(pos, rows["action"])
        torch.testing.assert_close(rows["next", "observation"], env.observation_from_position(nxt))
        torch.testing.assert_close(rows["next", "reward"].squeeze(-1), reward)
        assert torch.equal(rows["next", "terminated"].squeeze(-1), terminated)
