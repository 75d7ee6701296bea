"""The Goldfish study runner: agents, outputs, exact repeats, the CLI."""

from __future__ import annotations

import json

import pytest
import torch

from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.study import parse_agents, report_study, run_study


def _keep_replays(monkeypatch) -> list:
    """The table engine's ``IndexedEnsembleReplay`` memories, kept for a test to read after a run."""
    import gats_rl.study.engines as study

    memories = []

    class KeptReplay(study.IndexedEnsembleReplay):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            memories.append(self)

    monkeypatch.setattr(study, "IndexedEnsembleReplay", KeptReplay)
    return memories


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
    for name in ("returns.csv", "errors.csv", "curves.csv", "returns.png", "outcomes.png", "errors.png", "table.md",
                 "summary.json", "config.yaml", "snapshots.pt", "deaths.png", "states_DQN.png", "states_GATS-2.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0, name
    table = (tmp_path / "a" / "table.md").read_text()
    assert [line.split("|")[1].strip() for line in table.splitlines()[2:5]] == ["DQN", "GATS-2", "GATS-1+Dyna"]
    rows = (tmp_path / "a" / "returns.csv").read_text().splitlines()
    assert rows[0] == "agent,depth,dyna,seed,episode,step,return,outcome,last_move" and len(rows) > 20
    assert {r.rsplit(",", 1)[1] for r in rows[1:]} == {"planner", "epsilon"}
    # shark deaths split by who chose the fatal move, the same from the run and from its files
    deaths = [agent["shark_deaths"] for agent in a["summary"]["agents"]]
    assert all(sum(d["all"].values()) >= sum(d["last_10pct"].values()) for d in deaths)
    assert sum(d["all"]["epsilon"] for d in deaths) > 0
    # snapshots at every eval: parameters and visit counts, loadable without unpickling
    snaps = torch.load(tmp_path / "a" / "snapshots.pt", weights_only=True)
    dqn = snaps["DQN"]
    assert dqn["steps"].tolist()[-1] == cfg["study"]["steps"]
    assert dqn["visits"][-1].sum(-1).tolist() == [cfg["study"]["steps"]] * cfg["study"]["seeds"]
    assert torch.equal(dqn["2.weight"][-1], a["results"][0]["params"]["2", "weight"])
    # the pictures' planner is the run's: its error at the last eval is the one the run logged
    from gats_rl.envs.factory import goldfish_env
    from gats_rl.study.pictures import planner_values, q_from_snapshot

    layout = goldfish_env(cfg["env"]["goldfish"], 0.99).layout
    live = layout.cell_index(layout.live_cells())
    q_star = layout.q_star(0.99).reshape(-1, 4)
    gats = a["results"][1]
    entry = snaps[gats["agent"]]
    obs = goldfish_env(cfg["env"]["goldfish"], 0.99).observation_from_position(layout.all_cells())
    for seed in range(cfg["study"]["seeds"]):
        xi = planner_values(cfg, gats["depth"], q_from_snapshot(entry, -1, seed, obs))
        assert abs(float((xi[live] - q_star[live]).abs().max()) - gats["errors"][-1][2][seed]) < 1e-4
    # the errors: measured planner error within Proposition 1's bound gamma^H e_Q (exact model)
    for res in a["results"]:
        for _, e_q, e_plan in res["errors"]:
            for eq, ep in zip(e_q, e_plan):
                assert ep <= 0.99 ** res["depth"] * eq + 1e-4
    b = run_study(cfg, tmp_path / "b", progress=False)
    assert (tmp_path / "b" / "returns.csv").read_text() == (tmp_path / "a" / "returns.csv").read_text()
    assert b["summary"]["agents"][0]["last_10pct"] == a["summary"]["agents"][0]["last_10pct"]
    # re-reported from its files alone, the same table and death split
    (tmp_path / "a" / "table.md").unlink()
    assert main(["goldfish", "--report", str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "table.md").read_text() == table
    again = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert [agent["shark_deaths"] for agent in again["agents"]] == deaths


def test_the_table_engine_runs_the_same_study_as_the_tree_engine_on_trueModelEnv():
    """Same seeds: the same episodes (steps, returns, outcomes), e_Q and final weights."""
    import torch

    import gats_rl.study.engines as study

    cfg = load_config("goldfish_study_quick", ["study.steps=2000", "updates.learning_starts=300", "study.eval_every=1000",
                                               "updates.target_update_steps=500"])
    agents = parse_agents(["dqn", "gats-2", "gats-4"])
    fast = study.run_agents(agents, cfg, seeds=[0, 1], progress=False, engine="table")
    ref = study.run_agents(agents, cfg, seeds=[0, 1], progress=False, engine="tree")
    for f, r in zip(fast, ref):
        assert f["episodes"] == r["episodes"] and len(f["episodes"][0]) > 10, f["agent"]
        assert {o for eps in f["episodes"] for _, _, o in eps} >= {-1, 0}  # sharks and timeouts both happen
        for (sf, qf, pf), (sr, qr, pr) in zip(f["errors"], r["errors"]):
            assert sf == sr
            torch.testing.assert_close(torch.tensor(qf), torch.tensor(qr))
            torch.testing.assert_close(torch.tensor(pf), torch.tensor(pr), atol=1e-5, rtol=0)
        for key, value in f["params"].items(True, True):
            assert torch.equal(value, r["params"][key]), key


def test_raw_observations_reach_the_q_network_unchanged(monkeypatch):
    """With ``env.goldfish.observation: raw`` (the study's default) everything the Q network
    reads, acting, learning and measuring, is an integer (x, y) inside the grid."""
    import torch

    import gats_rl.study.engines as study
    from gats_rl.study.ensemble import StackedEnsemble

    seen = []
    for name in ("forward", "all_members"):
        original = getattr(StackedEnsemble, name)

        def record(self, x, params=None, _original=original):
            seen.append(x.detach().reshape(-1, 2).clone())
            return _original(self, x, params)

        monkeypatch.setattr(StackedEnsemble, name, record)
    # (the table engine's network calls; the compiled engine reads the same observation table,
    # tests/study/test_compiled.py checks that it runs the table engine's study)
    cfg = load_config("goldfish_study_quick", ["study.steps=400", "updates.learning_starts=100", "study.eval_every=200",
                                               "study.engine=table"])
    assert cfg["env"]["goldfish"]["observation"] == "raw"
    study.run_agents(parse_agents(["dqn", "gats-2"]), cfg, seeds=[0], progress=False)
    x = torch.cat(seen)
    assert torch.equal(x, x.round()) and x.min() == 0 and x[:, 0].max() == 9 and x[:, 1].max() == 9
    # the replay's batches hold visited positions, not only the table of all cells
    assert len(seen) > 100


def test_cli_goldfish_quick(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["goldfish", "updates.learning_starts=200", "study.eval_every=0", "--out", str(out), "--steps", "600", "--seeds", "1",
                 "--depths", "0", "1"]) == 0
    printed = capsys.readouterr().out
    assert "returns.png" in printed and (out / "table.md").exists()
    # the printed table fits a 100-column terminal and names every agent; table.md has every column
    table = printed[printed.index("agent "):printed.index("wall time")].strip().splitlines()
    assert max(len(line) for line in table) <= 100
    assert [line.split()[0] for line in table[2:]] == ["GATS-1+Dyna", "GATS-2+Dyna", "DQN", "GATS-1"]
    assert max(len(line) for line in (out / "table.md").read_text().splitlines()) > 100
    assert main(["goldfish", "--depths", "-1"]) == 2
    assert "depths must be >= 0 (>= 1 with Dyna-Q), got [-1]" in capsys.readouterr().err


def test_the_table_engine_feeds_each_dyna_member_its_own_generated_transitions_of_the_true_model(monkeypatch):
    """GATS-2 and GATS-2+Dyna side by side: every step, each Dyna member's memory gets
    ``dyna.num`` generated transitions drawn from the leaf edges of its own tree below the
    fish's cell, then the real step; the plain GATS members get the real steps only."""
    import torch

    import gats_rl.study.engines as study
    from gats_rl.envs.factory import goldfish_layout
    from gats_rl.study.tabular import leaf_edge_table

    memories = _keep_replays(monkeypatch)
    steps = 200
    cfg = load_config("goldfish_study_quick", [f"study.steps={steps}", "updates.learning_starts=100000", "study.eval_every=0",
                                               "env.goldfish.width=4", "env.goldfish.height=4",
                                               "env.goldfish.bucket=[3,0]", "dyna.num=3"])
    study.run_agents(parse_agents(["gats-2", "gats-2+dyna"]), cfg, seeds=[0, 1], progress=False)
    (replay,) = memories
    layout = goldfish_layout(cfg["env"]["goldfish"], cfg["loss"]["gamma"])
    start = int(layout.cell_index(torch.tensor(layout.start)))
    assert replay.size.tolist() == [steps, steps, 4 * steps, 4 * steps]  # members 2 and 3 are the Dyna agent's
    leaf_edges = None
    for k in range(4):
        rows = replay.flat[replay.offset[k]:replay.offset[k] + replay.size[k]].long()
        per_step = rows.reshape(steps, -1)
        real = per_step[:, -1]
        # The real steps chain: each starts where the last one went, or at the start cell.
        nxt, term = replay.next_flat[real], replay.term_flat[real]
        follows = (real[1:] // 4 == nxt[:-1]) | ((real[1:] // 4 == start) & term[:-1])
        assert bool(follows[:95].all()), k  # (the first timeout is at step 100)
        if k < 2:
            assert per_step.shape[1] == 1
            continue
        if leaf_edges is None:
            from tensordict import TensorDict

            from gats_rl.envs import GoldfishEnv, TrueModelEnv
            from gats_rl.study.tabular import EnumeratedModel
            env = GoldfishEnv(layout)
            cells = layout.all_cells()
            model = EnumeratedModel.from_env(TrueModelEnv.from_goldfish(env), TensorDict(
                {"observation": env.observation_from_position(cells), "position": cells}, [cells.shape[0]]))
            leaf_edges = leaf_edge_table(model, 2)[2]  # [root, S * A]
        generated = per_step[:, :3]
        assert bool(leaf_edges[(real // 4).unsqueeze(-1), generated].all()), k  # its own tree's leaf edges
        assert bool((generated[:, 0] != generated[:, 1]).all())  # drawn without replacement


def test_the_tree_engine_feeds_each_dyna_member_its_own_generated_transitions_of_the_true_model(monkeypatch):
    """The same check on the reference engine (``DynaQStage`` over the tree)."""
    import torch

    import gats_rl.study.engines as study
    from gats_rl.envs.factory import goldfish_env, goldfish_layout

    calls = []

    class RecordingReplay(study.EnsembleReplay):
        def add(self, member, rows):
            calls.append((member.clone(), rows.clone()))
            super().add(member, rows)

    monkeypatch.setattr(study, "EnsembleReplay", RecordingReplay)
    cfg = load_config("goldfish_study_quick", ["study.steps=200", "updates.learning_starts=100000", "study.eval_every=0",
                                               "env.goldfish.width=4", "env.goldfish.height=4",
                                               "env.goldfish.bucket=[3,0]", "dyna.num=3", "study.engine=tree"])
    agents = parse_agents(["gats-2", "gats-2+dyna"])
    study.run_agents(agents, cfg, seeds=[0, 1], progress=False)
    M = 4  # 2 agents x 2 seeds; members 2 and 3 are the Dyna agent's
    real = [(m, r) for m, r in calls if m.numel() == M and torch.equal(m, torch.arange(M))]
    generated = [(m, r) for m, r in calls if not (m.numel() == M and torch.equal(m, torch.arange(M)))]
    assert len(real) == 200 and len(generated) == 200  # one generated batch before each real step
    env = goldfish_env(cfg["env"]["goldfish"], cfg["loss"]["gamma"])
    assert env.layout == goldfish_layout(cfg["env"]["goldfish"], cfg["loss"]["gamma"])
    for member, rows in generated:
        assert set(member.tolist()) <= {2, 3}
        assert [int((member == k).sum()) for k in (2, 3)] == [3, 3]  # dyna.num per Dyna member
        pos = (rows["observation"] * env._scale).round().long()
        nxt, reward, terminated = env.transition(pos, rows["action"])
        torch.testing.assert_close(rows["next", "observation"], env.observation_from_position(nxt))
        torch.testing.assert_close(rows["next", "reward"].squeeze(-1), reward)
        assert torch.equal(rows["next", "terminated"].squeeze(-1), terminated)


def test_a_custom_layout_runs_end_to_end_through_overrides(tmp_path, capsys):
    """Size, start, bucket and sharks from the command line: the study runs on that grid,
    and the table's best return is that layout's (around the wall of sharks: 12 moves, 1 - 11 x 0.05)."""
    out = tmp_path / "custom"
    args = ["goldfish", "env.goldfish.width=7", "env.goldfish.height=5", "env.goldfish.start=[0,4]",
            "env.goldfish.bucket=[6,4]", "env.goldfish.sharks=[[3,4],[3,3],[3,2]]", "updates.learning_starts=200",
            "study.eval_every=500", "--out", str(out), "--steps", "1000", "--seeds", "2", "--depths", "0", "6",
            "--dyna-depths", "2"]
    assert main(args) == 0
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["best_return"] == pytest.approx(1 - 11 * 0.05)
    assert [r["agent"] for r in summary["agents"]] == ["DQN", "GATS-6", "GATS-2+Dyna"]
    import csv

    with open(out / "returns.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["outcome"] for r in rows} >= {"shark"}
    assert max(float(r["return"]) for r in rows) <= summary["best_return"] + 1e-6
    assert "GATS-6" in capsys.readouterr().out


def test_an_agent_is_the_keys_of_gats_rl_gats_and_its_shorthand_means_the_same():
    """``study.agents`` takes mappings of a name and gats-rl gats keys; each shorthand is
    exactly such a mapping. The UCT settings all agents share are planner.uct, and a
    config of the older study.uct form moves there."""
    from gats_rl.config import migrate_config
    from gats_rl.study import agent_settings

    long = parse_agents([{"name": "GATS-2+Dyna", "planner.depth": 2, "dyna.enabled": True},
                         {"name": "UCT-20-d10", "planner.type": "uct", "planner.uct.num_simulations": 20,
                          "planner.uct.max_depth": 10}, {"name": "DQN", "planner.depth": 0}])
    assert long == parse_agents(["gats-2+dyna", "uct-20-d10", "dqn"])
    assert agent_settings("gats-4") == ("GATS-4", {"planner.depth": 4})
    with pytest.raises(ValueError, match=r"a study agent sets .*got \['planner.gamma'\]"):
        parse_agents([{"name": "x", "planner.gamma": 0.5}])
    with pytest.raises(ValueError, match="dyna.enabled needs planner.type=full"):
        parse_agents([{"name": "x", "planner.type": "uct", "planner.uct.num_simulations": 2,
                       "planner.uct.max_depth": 2, "dyna.enabled": True}])
    cfg = load_config("goldfish_study_quick", ["planner.uct.backup=mean", "+study.agents=[{name: G, planner.depth: 3}]"])
    assert parse_agents(cfg["study"]["agents"])[0].depth == 3 and cfg["planner"]["uct"]["backup"] == "mean"
    old = migrate_config({"study": {"agents": ["dqn"], "uct": {"backup": "mean"}}, "planner": {}})
    assert old["planner"]["uct"] == {"backup": "mean"} and "uct" not in old["study"]


def test_parse_uct_agents():
    agents = parse_agents(["uct-20-d10", "UCT-340-d50"])
    assert [(a.name, a.depth, a.simulations, a.full_depth) for a in agents] == [
        ("UCT-20-d10", 10, 20, 0), ("UCT-340-d50", 50, 340, 0)]
    with pytest.raises(ValueError, match="UCT needs at least 1 simulation"):
        parse_agents(["uct-0-d10"])
    with pytest.raises(ValueError, match="'uct-<simulations>-d<max depth>'"):
        parse_agents(["uct-20-10"])


@pytest.mark.slow  # (~40 s; tests/study/test_tabular_uct.py checks table UCT against UCTSearchPolicy)
def test_uct_agents_run_the_same_study_on_both_engines(tmp_path):
    """UCT by table (compiled, or plain Python without numba) and UCTSearchPolicy on
    TrueModelEnv: the same episodes, e_Q, planner errors, model calls and final weights,
    next to a full-tree agent in the same batch."""
    import torch

    import gats_rl.study.engines as study

    cfg = load_config("goldfish_study_quick", ["study.steps=600", "updates.learning_starts=200", "study.eval_every=300",
                                               "updates.target_update_steps=300", "env.goldfish.width=5",
                                               "env.goldfish.height=5", "env.goldfish.bucket=[4,0]"])
    agents = parse_agents(["gats-2", "uct-6-d5", "uct-20-d3"])
    fast = study.run_agents(agents, cfg, seeds=[0, 1], progress=False, engine="table")
    ref = study.run_agents(agents, cfg, seeds=[0, 1], progress=False, engine="tree")
    for f, r in zip(fast, ref):
        assert f["episodes"] == r["episodes"] and len(f["episodes"][0]) > 3, f["agent"]
        for (sf, qf, pf), (sr, qr, pr) in zip(f["errors"], r["errors"]):
            assert sf == sr
            torch.testing.assert_close(torch.tensor(qf), torch.tensor(qr))
            torch.testing.assert_close(torch.tensor(pf), torch.tensor(pr), atol=1e-5, rtol=0)
        assert f["model_calls_per_decision"] == r["model_calls_per_decision"]
        for key, value in f["params"].items(True, True):
            assert torch.equal(value, r["params"][key]), key
    calls = {res["agent"]: res["model_calls_per_decision"] for res in fast}
    assert calls["GATS-2"] is None and all(0 < c <= 6 for c in calls["UCT-6-d5"])
    assert all(0 < c <= 20 for c in calls["UCT-20-d3"])
    rows = report_study(fast, cfg, tmp_path)["summary"]["agents"]  # the summary keeps the budgets used
    assert [r.get("model_calls_per_decision") for r in rows] == [None] + [pytest.approx(sum(c) / len(c)) for c in
                                                                          (calls["UCT-6-d5"], calls["UCT-20-d3"])]
    assert [r.get("simulations") for r in rows] == [None, 6, 20]
    # UCT's planner error is within e_Q (Proposition 1 with leaves as shallow as the root)
    for res in fast[1:]:
        for _, e_q, e_plan in res["errors"]:
            assert all(ep <= eq + 1e-4 for eq, ep in zip(e_q, e_plan))


@pytest.mark.parametrize("reward_on", ["arrival", "departure"])
def test_deaths_are_credited_to_whoever_moved_the_fish_into_the_shark(reward_on):
    """With epsilon 1 every move is random, so every shark death is an epsilon move's; with
    epsilon 0 none is; on both engines. (This cannot tell *which* move is credited, since all
    moves are alike here: the test below, at epsilon 0.5, checks that.)"""
    import gats_rl.study.engines as study
    from gats_rl.study.report import shark_deaths

    for eps, who, engines in ((1.0, "epsilon", ("table", "tree")), (0.0, "planner", ("table",))):
        steps = 3000 if eps == 0 else 800  # (random play meets a shark quickly)
        cfg = load_config("goldfish_study_quick", [f"study.steps={steps}", "study.eval_every=0", f"exploration.eps={eps}",
                                                   f"env.goldfish.reward_on={reward_on}", "updates.learning_starts=500"])
        for engine in engines:
            res = study.run_agents(parse_agents(["dqn"]), cfg, seeds=[0, 1], progress=False, engine=engine)[0]
            deaths = shark_deaths(res)["all"]
            other = "planner" if who == "epsilon" else "epsilon"
            assert deaths[who] > 0 and deaths[other] == 0, (eps, engine, deaths)


def test_logger_progress_false_silences_the_study_bar(tmp_path, monkeypatch):
    import gats_rl.study.runner as runner

    seen = []

    def stop(agents, cfg, seeds, *, progress=True, **kwargs):
        seen.append(progress)
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_agents", stop)
    for value in ("true", "false"):
        cfg = load_config("goldfish_study_quick", [*TINY, "study.workers=1", f"logger.progress={value}"])
        with pytest.raises(KeyboardInterrupt):
            run_study(cfg, tmp_path / value)
    assert seen == [True, False]


@pytest.mark.parametrize("preset, agents, extra", [
    ("goldfish_study_quick", ["dqn", "gats-2+dyna"], ["buffer.size=300"]),  # rings that wrap, too
    ("goldfish_study_notebook", ["dqn", "gats-2"], []),
    ("goldfish_study_notebook", ["dqn", "gats-2+dyna"], ["env.goldfish.reward_on=arrival"]),
    # With rewards on departure a tree below the bucket has no leaf edges: fewer draws there.
    ("goldfish_study_notebook", ["dqn", "gats-2+dyna"], []),
    ("goldfish_study_quick", ["dqn", "gats-2+dyna"], ["env.goldfish.reward_on=departure"]),
])
def test_the_table_engine_writes_its_replay_in_blocks_to_the_same_result_as_step_by_step(monkeypatch, preset, agents,
                                                                                          extra):
    """Rows held until the next sample (``_PendingRows``, ``_PendingNotebookRows``) give the
    same run, to the bit, as one write per step, with Dyna-Q members and updates."""
    import torch

    import gats_rl.study.engines as study

    cfg = load_config(preset, ["study.steps=1500", "updates.learning_starts=200", "study.eval_every=0", "dyna.num=3",
                               "study.seeds=2", "study.engine=table", *extra])
    agents = parse_agents(agents)
    blocks = study.run_agents(agents, cfg, seeds=[0, 1], progress=False)
    calls = []

    def write_generated(pending, flat, valid):
        if valid is None:
            pending.replay.add_blocks(pending.dyna_ids, flat)
        else:  # draw_leaf_edges' rows (owner, state * A + action)
            pending.replay.add_grouped(pending.dyna_ids.unsqueeze(-1).expand_as(flat)[valid], flat[valid])
            draws.append(int((~valid).sum()))

    draws = []

    class EachStep(study._PendingRows):  # the writes of one step, as they come
        def add(self, real, generated=None):
            calls.append(generated is not None)
            if generated is not None:
                write_generated(self, *generated)
            self.replay.add_each(real)

    class EachNotebookStep(study._PendingNotebookRows):
        def add(self, state, action, next_state, over, generated=None):
            calls.append(generated is not None)
            self.replay.add_steps(state, action, next_state, over)
            if generated is not None:
                write_generated(self, *generated)

    monkeypatch.setattr(study, "_PendingRows", EachStep)
    monkeypatch.setattr(study, "_PendingNotebookRows", EachNotebookStep)
    each = study.run_agents(agents, cfg, seeds=[0, 1], progress=False)
    assert len(calls) == 1500 and all(calls) == any(a.dyna for a in agents)  # (the held rows were used)
    departure = cfg["env"]["goldfish"]["reward_on"] == "departure"
    assert (sum(draws) > 0) == (departure and any(a.dyna for a in agents))  # (short draws were met)
    for b, e in zip(blocks, each):
        assert b["episodes"] == e["episodes"] and len(b["episodes"][0]) > 5
        for key, value in b["params"].items(True, True):
            assert torch.equal(value, e["params"][key]), key


@pytest.mark.parametrize("reward_on", ["arrival", "departure"])
def test_a_shark_death_credited_to_the_planner_was_the_greedy_move_and_one_off_greedy_to_epsilon(monkeypatch, reward_on):
    """Epsilon 0.5 and a fixed Q (no update), so the planner's move in each cell is known:
    replaying the stored steps, the fatal move of every death credited to the planner is the
    greedy action of its cell, and every fatal move that is not is credited to epsilon. With
    rewards on departure the fatal move is the one before the last (the last only leaves)."""
    from torch import nn

    import gats_rl.study.engines as study
    from gats_rl.envs.factory import goldfish_env
    from gats_rl.study.ensemble import StackedEnsemble

    memories = _keep_replays(monkeypatch)
    steps = 3000
    cfg = load_config("goldfish_study_quick", [f"study.steps={steps}", "study.eval_every=0", "exploration.eps=0.5",
                                               f"env.goldfish.reward_on={reward_on}", f"updates.learning_starts={steps + 1}"])
    res = study.run_agents(parse_agents(["dqn"]), cfg, seeds=[0, 1], progress=False)[0]
    (replay,) = memories
    env = goldfish_env(cfg["env"]["goldfish"], cfg["loss"]["gamma"])
    nets = []
    for k in range(2):
        net = nn.Sequential(nn.Linear(2, 50), nn.ReLU(), nn.Linear(50, 4))
        res["params"][k].to_module(net)
        nets.append(net)
    greedy = StackedEnsemble(None, members=nets).all_members(
        env.observation_from_position(env.layout.all_cells())).argmax(-1)  # [member, state row]
    back = 1 if reward_on == "arrival" else 2
    counted = {"planner": 0, "epsilon": 0, "off_greedy": 0}
    for k in range(2):
        rows = replay.flat[replay.offset[k]:replay.offset[k] + replay.size[k]].long()
        for (end, _, outcome), explored in zip(res["episodes"][k], res["last_move_explored"][k]):
            if outcome != -1:
                continue
            fatal = int(rows[end - back])
            state, action = fatal // 4, fatal % 4
            assert bool(replay.term_flat[fatal]) == (reward_on == "arrival")  # (the row is the step it claims)
            if not explored:
                assert action == int(greedy[k, state]), (k, end)
                counted["planner"] += 1
            else:
                counted["epsilon"] += 1
            if action != int(greedy[k, state]):
                assert explored, (k, end)
                counted["off_greedy"] += 1
    assert min(counted.values()) > 0, counted  # deaths of both kinds, and off-greedy ones, were met
