"""GATSTrainer (Algorithm 1): true-model GATS learns, the Pong loop with GDM, Q' and optimism runs end to end."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.envs import TrueModelEnv
from gats_rl.planners.dyna import transition_keys
from gats_rl.trainers.loop import GATSTrainer
from tests.helpers import (
    SMALL_GDM,
    SMALL_GOLDFISH,  # noqa: E402
)

SMALL = [
    *SMALL_GOLDFISH,
    "collector.frames_per_batch=64", "collector.init_random_frames=1024", "updates.learning_starts=1024",
    "exploration.annealing_frames=6000", "updates.target_update_interval=200", "eval.every_frames=0",
    "logger.progress=false", "checkpoint.every_frames=0",
]


UCT = ["planner.type=uct", "planner.uct.num_simulations=20", "planner.uct.max_depth=6"]


# (UCT's: ~70 s, `slow`; UCT's search is checked in tests/planners/test_uct.py)
@pytest.mark.parametrize("extra", [[], ["dyna.enabled=true", "dyna.strategy=leaves"],
                                   pytest.param(UCT, marks=pytest.mark.slow, id="uct")])
def test_gats_with_the_true_model_improves_its_return(tmp_path, extra):
    cfg = load_config("gats_goldfish", [*SMALL, "collector.total_frames=12288", *extra])
    trainer = GATSTrainer(cfg, tmp_path / "run")
    summary = trainer.train()
    rets = np.array([e[2] for e in trainer.episode_log])
    k = max(1, len(rets) // 10)
    assert rets[-k:].mean() > rets[:k].mean() + 0.3, (rets[:k].mean(), rets[-k:].mean())
    assert summary["planner_depth"] == (6 if extra == UCT else 2)
    if extra == UCT:
        assert type(trainer.planner).__name__ == "UCTSearchPolicy" and trainer.planner.num_simulations == 20
    elif extra:
        assert summary["generated_buffer_size"] > 1000
        batch = trainer.sample_batch()
        assert batch.shape == (64,) and set(batch.keys(True, True)) == set(transition_keys(["observation", "position"]))
        # The planner's tree is consumed by the Dyna stage: it never reaches the real replay buffer.
        stored = trainer.buffer.storage[: len(trainer.buffer)]
        assert "search_tree" not in stored.keys(True) and "plan_value" not in stored.keys(True)


def test_gats_planner_acts_on_real_goldfish_states(tmp_path):
    cfg = load_config("gats_goldfish", [*SMALL, "collector.total_frames=64", "planner.depth=3"])
    trainer = GATSTrainer(cfg, tmp_path / "run")
    assert isinstance(trainer.model_env, TrueModelEnv)
    td = trainer.env.reset()
    out = trainer.planner(td.clone())
    assert out["plan_value"].shape == (16, 4) and out["action"].shape == (16,)
    # Xi against enumerating all 4^3 action sequences on the true Goldfish model, with the
    # trainer's own Q at the leaves (a terminal move ends the sum there).
    env, gamma = trainer.env.base_env, float(cfg["loss"]["gamma"])

    def q(pos):
        return trainer.q(TensorDict({"observation": env.observation_from_position(pos)}, pos.shape[:1]))["action_value"]

    start = td["position"][:1]
    expected = torch.full((4,), -float("inf"))
    for seq in itertools.product(range(4), repeat=3):
        pos, ret, ended = start, 0.0, False
        for h, a in enumerate(seq):
            pos, r, term = env.transition(pos, torch.tensor([a]))
            ret += gamma**h * float(r)
            if bool(term):
                ended = True
                break
        if not ended:
            ret += gamma**3 * float(q(pos).max())
        expected[seq[0]] = max(float(expected[seq[0]]), ret)
    torch.testing.assert_close(out["plan_value"], expected.expand(16, 4), rtol=1e-5, atol=1e-5)
    assert torch.equal(out["action"], out["plan_value"].argmax(-1))
    with pytest.raises(ValueError, match="needs an env with a known model"):
        GATSTrainer(load_config("gats_goldfish", ["env.name=Pong", "network.type=nature_cnn"]), tmp_path / "pong")


def test_cli_gats_runs(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["gats", "--depth", "1", "--run-dir", str(run), *SMALL, "collector.total_frames=1024",
                 "collector.init_random_frames=512", "updates.learning_starts=512"]) == 0
    out = capsys.readouterr().out
    assert '"planner_depth": 1' in out and (run / "returns.png").exists()


def test_gats_pong_with_the_learned_model_runs_end_to_end(tmp_path):
    """Real ALE Pong, a reduced GDM: planning on GATSWorldModelEnv, GDM + RP updates in the loop
    (under bf16 autocast, planning in float32), resume."""
    small_gdm = [*SMALL_GDM, "world_model.update_every=16", "world_model.learning_starts=96", "world_model.autocast=bfloat16"]
    args = ["collector.total_frames=256", "collector.init_random_frames=96", "updates.learning_starts=96",
            "planner.start_frames=96", "buffer.size=1000", "eval.every_frames=0", "checkpoint.every_frames=128",
            "logger.progress=false", "buffer.storage=tensor", *small_gdm]
    from gats_rl.envs import GATSWorldModelEnv

    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), tmp_path / "run")
    assert isinstance(trainer.model_env, GATSWorldModelEnv) and trainer.planner.num_actions == 3
    before = [p.detach().clone() for p in trainer.world_model.generator.parameters()]
    dtypes = set()
    # The first conv's output: the residual form adds its bf16 change to the float32 last frame.
    hook = trainer.world_model.generator.encoder[0].register_forward_hook(lambda m, i, o: dtypes.add(o.dtype))
    summary = trainer.train()
    hook.remove()
    assert dtypes == {torch.float32, torch.bfloat16}, dtypes  # planning in fp32, updates in bf16
    assert summary["frames"] == 256 and summary["gdm_updates"] == (256 - 96) // 16
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.world_model.generator.parameters()))
    td = trainer.env.reset()
    out = trainer.planner(td.clone())
    assert out["plan_value"].shape == (1, 3) and torch.isfinite(out["plan_value"]).all()
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["world_model"]["updates"] == summary["gdm_updates"]
    resumed = GATSTrainer(load_config("gats_pong_cpu_short", [*args, "collector.total_frames=320"]), tmp_path / "run",
                          resume=True)
    assert resumed.world_model.updates == summary["gdm_updates"]
    for a, b in zip(resumed.world_model.generator.parameters(), trainer.world_model.generator.parameters()):
        assert torch.equal(a, b)
    assert resumed.train()["gdm_updates"] == (320 - 96) // 16


def _to_the_old_format(run):
    """Rewrites a GATS Pong run folder as the package wrote it before one schema: config
    key ``gdm`` (not ``world_model``) without ``rp_transitions``, world-model state under
    the online learner's old names (``rp``, ``opt_g``, ...), no state versions."""
    import yaml

    from gats_rl.checkpoint import atomic_save
    from gats_rl.world_model import WorldModelLearner

    def old_cfg(cfg):
        cfg = dict(cfg)
        cfg["gdm"] = {k: v for k, v in cfg.pop("world_model").items() if k != "rp_transitions"}
        return cfg

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["config"] = old_cfg(state["config"])
    old_names = {v: k for k, v in WorldModelLearner.LEGACY_KEYS.items()}
    state["world_model"] = {old_names.get(k, k): v for k, v in state["world_model"].items()}
    state.pop("folders", None)
    atomic_save(state, run / "checkpoint.pt")
    (run / "config.yaml").write_text(yaml.safe_dump(old_cfg(yaml.safe_load((run / "config.yaml").read_text()))))


def test_a_gats_run_folder_of_the_older_format_resumes_from_the_command_line(tmp_path):
    """Config keys and world-model state names of before the redesign: the run resumes
    with the same weights (config migrated, added settings at their old meaning)."""
    run = tmp_path / "run"
    args = ["collector.total_frames=192", "collector.init_random_frames=96", "updates.learning_starts=96",
            "planner.start_frames=96", "buffer.size=1000", "eval.every_frames=0", "checkpoint.every_frames=0",
            "logger.progress=false", "buffer.storage=tensor", *SMALL_GDM, "world_model.learning_starts=96"]
    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), run)
    trainer.train()
    _to_the_old_format(run)
    resumed = GATSTrainer(load_config(run / "config.yaml", ["collector.total_frames=256"]), run, resume=True)
    for a, b in zip(resumed.world_model.reward_predictor.parameters(), trainer.world_model.reward_predictor.parameters()):
        assert torch.equal(a, b)
    assert resumed.world_model.updates == trainer.world_model.updates > 0
    assert main(["gats", "--resume", str(run), "collector.total_frames=256", "logger.progress=false"]) == 0


def _tiny_pong(*extra):
    """gats_pong_cpu_short at test size: planning and learning from frame 96, small GDM, no eval or checkpoints."""
    return ["collector.init_random_frames=96", "updates.learning_starts=96", "planner.start_frames=96",
            "buffer.size=1000", "eval.every_frames=0", "checkpoint.every_frames=0", "logger.progress=false",
            "buffer.storage=tensor", *SMALL_GDM, "world_model.learning_starts=96", *extra]


def test_q_prime_learns_in_the_loop_and_bootstraps_the_leaves(tmp_path):
    args = _tiny_pong("collector.total_frames=192", "q_prime.enabled=true")
    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), tmp_path / "run")
    assert trainer.planner.value_module is trainer.q_prime.network
    before = [p.detach().clone() for p in trainer.q_prime.network.parameters()]
    trainer.train()
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.q_prime.network.parameters()))
    gaps = (tmp_path / "run" / "logs" / "scalars" / "q_prime" / "q_gap.csv").read_text().strip().splitlines()
    assert len(gaps) == (192 - 96) // 16
    with pytest.raises(ValueError, match="q_prime.enabled needs planner.model='gdm'"):
        GATSTrainer(load_config("gats_goldfish", ["+q_prime.enabled=true"]), tmp_path / "gf")


def test_wasserstein_optimism_in_the_loop(tmp_path):
    args = _tiny_pong("collector.total_frames=160", "optimism.enabled=true")
    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), tmp_path / "run")
    assert float(trainer.greedy.eps) == 0.0  # optimism replaces epsilon-greedy
    before = [p.detach().clone() for p in trainer.c_net.parameters()]
    # C learns "the same way we learn Q" on the bonus: every Q update is followed by one
    # C update whose reward is the Wasserstein bonus of that same batch.
    # (The generator draws its own noise, so the bonus is read where it is computed.)
    seen, bonuses, c_update = [], [], trainer.c_learner.update
    hook = trainer.bonus.register_forward_hook(lambda m, i, out: bonuses.append(out["bonus"].clone()))

    def spy(batch):
        reward = batch["next", "reward"].reshape(-1)
        seen.append(bool(bonuses) and torch.equal(reward, bonuses[-1].reshape(-1).to(reward.dtype))
                    and not torch.equal(reward, reward.new_zeros(reward.shape)))
        return c_update(batch)

    trainer.c_learner.update = spy
    trainer.train()
    hook.remove()
    assert len(seen) == len(bonuses) == trainer.counters["updates"] > 0 and all(seen)
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.c_net.parameters()))
    td = trainer.env.reset()
    out = trainer.actor(td.clone())
    torch.testing.assert_close(out["optimistic_value"], out["plan_value"] + trainer.c_net(td.clone())["action_value"])
    assert int(out["action"]) == int(out["optimistic_value"].argmax(-1))
    assert "optimism" in torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)


def test_gats_on_the_gdm_with_q_prime_optimism_and_dyna_resumes_every_part(tmp_path):
    """All of Algorithm 1 on at once (learned model, Q', Wasserstein optimism, Dyna-Q):
    a resumed run holds the checkpoint's world model, Q', bonus network C (and its target
    and optimiser) and both buffers; the Dyna buffer stores frame stacks compactly."""
    from gats_rl.checkpoint import load_checkpoint

    args = ["collector.total_frames=192", "collector.init_random_frames=96", "updates.learning_starts=96",
            "planner.start_frames=96", "buffer.size=1000", "eval.every_frames=0", "checkpoint.every_frames=0",
            "logger.progress=false", "buffer.storage=tensor", "checkpoint.save_buffer=true", "q_prime.enabled=true",
            "optimism.enabled=true", "dyna.enabled=true", "dyna.num=2", *SMALL_GDM, "world_model.learning_starts=96"]
    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), tmp_path / "run")
    trainer.train()
    assert len(trainer.generated) > 0
    stored = trainer.generated.storage[:1]
    assert ("next", "pixels_newest") in stored.keys(True) and ("next", "pixels") not in stored.keys(True)
    saved = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert {"world_model", "q_prime", "optimism"} <= set(saved) and set(saved["folders"]) == {"buffer",
                                                                                              "generated_buffer"}
    resumed = GATSTrainer(load_config("gats_pong_cpu_short", [*args, "collector.total_frames=256"]), tmp_path / "run",
                          resume=True)
    for name, a, b in (("Q'", resumed.q_prime.network, trainer.q_prime.network), ("C", resumed.c_net, trainer.c_net),
                       ("generator", resumed.world_model.generator, trainer.world_model.generator)):
        for x, y in zip(a.state_dict().values(), b.state_dict().values()):
            assert torch.equal(x, y), name
    for x, y in zip(resumed.c_learner.loss.state_dict().values(), trainer.c_learner.loss.state_dict().values()):
        assert torch.equal(x, y)  # C's target network too
    assert resumed.c_learner.optim.state_dict()["state"].keys() == trainer.c_learner.optim.state_dict()["state"].keys()
    assert resumed.q_prime.optim.state_dict()["state"]  # Q''s Adam moments came back
    assert len(resumed.generated) == len(trainer.generated) and len(resumed.buffer) == len(trainer.buffer) == 192
    i = torch.arange(len(trainer.generated))
    assert torch.equal(resumed.generated[i]["next", "pixels"], trainer.generated[i]["next", "pixels"])
    assert resumed.train()["frames"] == 256


def test_uct_plans_on_the_learned_model_in_the_loop(tmp_path):
    """planner.type=uct on GDM + RP: after the warm-up, every decision spends at most
    num_simulations model calls, its visit counts sum to the budget, and the batches keep
    the planner's keys from before the switch on."""
    args = _tiny_pong("collector.total_frames=128", "planner.type=uct", "planner.uct.num_simulations=5",
                      "planner.uct.max_depth=4")
    batches = []
    trainer = GATSTrainer(load_config("gats_pong_cpu_short", args), tmp_path / "run",
                          on_batch=lambda _, data: batches.append(data.clone()))
    trainer.train()
    planned = [b for b in batches if bool(b["model_calls"].gt(0).any())]
    assert len(planned) == (128 - 96) // 16
    for b in planned:
        assert int(b["model_calls"].max()) <= 5 and b["visit_count"].sum(-1).eq(5).all()
        assert torch.equal(b["chosen_plan_value"], b["plan_value"].amax(-1, keepdim=True))  # (actions: eps-greedy)
    with pytest.raises(ValueError, match="dyna.enabled needs planner.type=full"):
        GATSTrainer(load_config("gats_goldfish", ["planner.type=uct", "dyna.enabled=true"]), tmp_path / "d")
    with pytest.raises(Exception, match="planner.type"):
        load_config("gats_goldfish", ["planner.type=mcts"])
