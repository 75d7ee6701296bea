import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.models.ensemble import EnsembleQValues, StackedEnsemble
from gats_rl.trainers.goldfish_study import EnsembleDQN, EnsembleReplay, parse_agents, run_study


def make_member():
    return nn.Sequential(nn.Linear(2, 50), nn.ReLU(), nn.Linear(50, 4))


def _batch(K, B, seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.rand(K, B, 2, generator=g), "action": torch.randint(4, (K, B), generator=g),
        ("next", "observation"): torch.rand(K, B, 2, generator=g), ("next", "reward"): torch.randn(K, B, 1, generator=g),
        ("next", "terminated"): torch.rand(K, B, 1, generator=g) < 0.2,
    }, [K, B])


@pytest.mark.parametrize("optim", ["sgd", "adam"])
def test_each_ensemble_member_updates_as_if_trained_alone(optim):
    K, gamma = 4, 0.99
    ens = StackedEnsemble(make_member, seeds=[3, 1, 4, 1])
    learner = EnsembleDQN(ens, gamma=gamma, lr=0.05, momentum=0.9, optim=optim)
    alone = [ens.member(k) for k in range(K)]
    targets = [copy.deepcopy(net) for net in alone]
    opts = [torch.optim.SGD(n.parameters(), lr=0.05, momentum=0.9) if optim == "sgd" else
            torch.optim.Adam(n.parameters(), lr=0.05) for n in alone]
    for step in range(3):  # several steps, so momentum / Adam state matters too
        batch = _batch(K, 16, seed=step)
        learner.update(batch)
        for k in range(K):
            b = batch[k]
            q = alone[k](b["observation"]).gather(-1, b["action"].unsqueeze(-1)).squeeze(-1)
            with torch.no_grad():
                nq = targets[k](b["next", "observation"]).max(-1).values
                y = b["next", "reward"].squeeze(-1) + gamma * (~b["next", "terminated"].squeeze(-1)) * nq
            loss = nn.functional.smooth_l1_loss(q, y)
            opts[k].zero_grad()
            loss.backward()
            opts[k].step()
    for k in range(K):
        for (name, p_alone), p_ens in zip(alone[k].named_parameters(), ens.member(k).parameters()):
            torch.testing.assert_close(p_ens, p_alone, atol=1e-5, rtol=1e-5, msg=f"member {k} {name}")
    # members with the same seed saw different batches, so they differ now
    assert not torch.equal(ens.member(1)[0].weight, ens.member(3)[0].weight)


def test_ensemble_q_values_use_each_nodes_member():
    ens = StackedEnsemble(make_member, seeds=[0, 1, 2])
    obs = torch.rand(10, 2)
    member = torch.tensor([0, 1, 2, 2, 1, 0, 0, 1, 2, 0])
    out = EnsembleQValues(ens)(TensorDict({"observation": obs, "member": member.unsqueeze(-1)}, [10]))
    for i in range(10):
        torch.testing.assert_close(out["action_value"][i], ens.member(int(member[i]))(obs[i]), atol=1e-6, rtol=1e-6)


def test_ensemble_replay_keeps_members_apart():
    example = TensorDict({"x": torch.zeros(1)}, [1])
    rb = EnsembleReplay(3, capacity=5, example=example, generator=torch.Generator().manual_seed(0))
    member = torch.tensor([2, 0, 2, 2, 1, 0, 2, 2, 2])
    rb.add(member, TensorDict({"x": member.float() * 10 + torch.arange(9)}, [9]))
    assert rb.size.tolist() == [2, 1, 5]  # member 2 wrote 6 rows into a ring of 5
    sample = rb.sample(200)
    for k in range(3):
        assert torch.all((sample["x"][k] // 10) == k)
    assert set(sample["x"][2].tolist()) == {22.0, 23.0, 26.0, 27.0, 28.0}  # the oldest row (20) was overwritten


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
