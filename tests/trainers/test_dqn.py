import time

import pytest
import torch

from gats_rl.checkpoint import load_checkpoint, rng_state
from gats_rl.config import load_config
from gats_rl.envs import GoldfishLayout
from gats_rl.trainers.collectors import make_collector
from gats_rl.trainers.loop import DQNTrainer, TrainingInterrupted
from tests.helpers import SMALL_GOLDFISH

SMALL = [
    *SMALL_GOLDFISH,
    "env.num_envs=16", "collector.frames_per_batch=64", "collector.init_random_frames=1024",
    "updates.learning_starts=1024", "exploration.annealing_frames=10000", "updates.target_update_interval=200",
    "eval.every_frames=5000", "eval.episodes=4", "logger.progress=false", "checkpoint.every_frames=0",
]


def small_cfg(*extra):
    return load_config("dqn_goldfish", [*SMALL, *extra])


def optimal_return(layout: GoldfishLayout) -> float:
    """Undiscounted return of the shortest path from start to bucket (no shark is ever in the way here)."""
    steps = abs(layout.bucket[0] - layout.start[0]) + abs(layout.bucket[1] - layout.start[1])
    return 1.0 - layout.step_cost * (steps - 1)


def test_dqn_learns_small_goldfish_within_5_percent_of_optimal(tmp_path):
    cfg = small_cfg("collector.total_frames=30720")
    t0 = time.process_time()
    trainer = DQNTrainer(cfg, tmp_path / "run")
    before = trainer.evaluate()
    summary = trainer.train()
    cpu = time.process_time() - t0
    opt = optimal_return(GoldfishLayout(width=5, height=5, bucket=(4, 0)))
    assert opt == pytest.approx(0.85)
    after = trainer.evaluate()
    assert after >= 0.95 * opt, (before, after, summary)
    assert after > before
    assert cpu < 60 * 2, cpu  # 2 cores: under a minute of wall time
    assert (tmp_path / "run" / "returns.png").stat().st_size > 0
    assert (tmp_path / "run" / "episode_returns.csv").read_text().count("\n") == summary["episodes"] + 1


def _short_run(run_dir, *extra, **kw):
    trainer = DQNTrainer(small_cfg("collector.total_frames=4096", "checkpoint.save_buffer=true", *extra), run_dir, **kw)
    return trainer, trainer.train()


def test_seeded_runs_repeat_exactly(tmp_path):
    t1, s1 = _short_run(tmp_path / "a")
    t2, s2 = _short_run(tmp_path / "b")
    assert t1.episode_log == t2.episode_log and len(t1.episode_log) > 10
    for p1, p2 in zip(t1.q.parameters(), t2.q.parameters()):
        assert torch.equal(p1, p2)
    t3, _ = _short_run(tmp_path / "c", "seed=1")
    assert not all(torch.equal(p1, p3) for p1, p3 in zip(t1.q.parameters(), t3.q.parameters()))


def test_trainer_stores_the_same_data_from_the_reused_batch_buffer_as_from_copied_batches(tmp_path):
    """The trainer's direct collector yields its own batch buffer, overwritten by the next
    batch (``reuse_batch``): the buffer, the episodes and the weights must equal those of
    a trainer whose collector yields a fresh copy of every batch."""

    cfg = small_cfg("collector.total_frames=4096")
    reused = DQNTrainer(cfg, tmp_path / "reused")
    reused.train()  # (each run draws from the global RNG its constructor seeded: one after the other)
    copied = DQNTrainer(cfg, tmp_path / "copied", reuse_batch=False)
    copied.train()
    assert len(reused.buffer) == len(copied.buffer) == 4096
    stored_r, stored_c = reused.buffer[:4096], copied.buffer[:4096]
    assert set(stored_r.keys(True, True)) == set(stored_c.keys(True, True))
    for key in stored_c.keys(True, True):
        assert torch.equal(stored_r[key], stored_c[key]), key
    assert reused.episode_log == copied.episode_log and len(reused.episode_log) > 10
    for p1, p2 in zip(reused.q.parameters(), copied.q.parameters()):
        assert torch.equal(p1, p2)
    # (after the runs: stepping an env here would change what the run sees)
    for same in (True, False):
        it = iter(make_collector(cfg, reused.env, reused.policy, reuse_batch=same))
        first = next(it)
        first_obs = first["observation"].clone()
        second = next(it)
        assert (second is first) == same  # the reused buffer is overwritten in place
        assert not torch.equal(second["observation"], first_obs) and torch.equal(first["observation"], first_obs) != same


def _assert_equal_state(a, b, where=""):
    """Nested dicts / lists of tensors and numbers are equal, leaf by leaf."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _assert_equal_state(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_equal_state(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, torch.as_tensor(b)), where
    else:
        assert a == b, where


def test_killed_run_resumes_its_weights_target_optimiser_epsilon_rng_and_counters(tmp_path):
    """Killed after its 2nd checkpoint (2048 frames), a run loads exactly what that
    checkpoint saved: Q, the target network, the optimiser state, epsilon, the RNG
    states, the counters and the buffer; then it runs to the same totals as an
    uninterrupted run (not the same returns: the envs restart from a reset)."""
    ref, ref_summary = _short_run(tmp_path / "ref", "checkpoint.every_frames=1024")

    def crash(counters):
        if counters["frames"] >= 2500:
            raise TrainingInterrupted("simulated kill")

    with pytest.raises(TrainingInterrupted):
        _short_run(tmp_path / "run", "checkpoint.every_frames=1024", stop_hook=crash)
    saved = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert saved["counters"]["frames"] == 2048  # the last checkpoint before the crash
    resumed = DQNTrainer(small_cfg("collector.total_frames=4096", "checkpoint.save_buffer=true",
                                   "checkpoint.every_frames=1024"), tmp_path / "run", resume=True)
    loss_state = resumed.learner.loss.state_dict()
    assert any(k.startswith("value_network_params.") for k in loss_state)
    assert any(k.startswith("target_value_network_params.") for k in loss_state)
    _assert_equal_state(loss_state, saved["loss"], "loss")  # Q and its target
    # the target differs from Q here, so both had to be restored, not one copied to the other
    q = {k.split(".", 1)[1]: v for k, v in loss_state.items() if k.startswith("value_network_params.")}
    t = {k.split(".", 1)[1]: v for k, v in loss_state.items() if k.startswith("target_value_network_params.")}
    assert any(not torch.equal(q[k], t[k]) for k in q)
    _assert_equal_state(resumed.learner.optim.state_dict(), saved["optim"], "optim")
    assert resumed.learner.optim.state_dict()["state"]  # momentum / RMSprop state is not empty
    _assert_equal_state(resumed.greedy.state_dict(), saved["greedy"], "greedy")
    assert float(resumed.greedy.eps) == float(saved["greedy"]["eps"]) < 1.0
    assert resumed.learner.target_updater.counter == saved["target_updater"]["counter"]
    _assert_equal_state(rng_state(), saved["rng"], "rng")
    _assert_equal_state(resumed.counters, saved["counters"], "counters")
    assert len(resumed.buffer) == 2048
    summary = resumed.train()
    for key in ("frames", "updates", "buffer_size", "last_ckpt_frames", "last_eval_frames"):
        assert summary[key] == ref_summary[key], key
    assert len(resumed.buffer) == len(ref.buffer) == 4096


def test_resume_refuses_another_config(tmp_path):
    _short_run(tmp_path / "run")
    with pytest.raises(ValueError, match=r"another config.*optim.lr: checkpoint has 0.001, config has 0.5"):
        _short_run(tmp_path / "run", "optim.lr=0.5", resume=True)
    # Extending a run is allowed.
    _, summary = _short_run(tmp_path / "run", "collector.total_frames=5120", resume=True)
    assert summary["frames"] == 5120


def test_new_run_refuses_to_overwrite_a_checkpoint(tmp_path):
    _short_run(tmp_path / "run")
    with pytest.raises(FileExistsError, match="already holds a checkpoint"):
        _short_run(tmp_path / "run")


def test_checkpoint_loads_with_weights_only(tmp_path):
    _short_run(tmp_path / "run")
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["counters"]["frames"] == 4096
    assert any(k.startswith("target_value_network_params") for k in state["loss"])


def test_dqn_pong_smoke(tmp_path):
    """The Atari path end to end: Nature CNN, memmap buffer with compact frames, Double DQN."""
    cfg = load_config("dqn_pong_cpu_short", [
        "collector.total_frames=320", "collector.init_random_frames=160", "updates.learning_starts=160",
        "buffer.size=1000", "eval.every_frames=0", "checkpoint.every_frames=0", "logger.progress=false",
    ])
    trainer = DQNTrainer(cfg, tmp_path / "pong")
    summary = trainer.train()
    assert summary["frames"] == 320 and summary["updates"] == 40
    batch = trainer.buffer.sample()
    assert batch["pixels"].dtype == torch.uint8 and batch["next", "pixels"].shape[-3:] == (4, 84, 84)
    assert torch.equal(batch["next", "pixels"][:, :3], batch["pixels"][:, 1:])


def test_two_collector_workers_count_every_frame_once_and_resume(tmp_path):
    """collector.backend=process with 2 workers runs TorchRL's multi-process collector: every
    frame is stored once, both workers' envs contribute, the weights reach the workers, and a
    resume continues the counters."""
    args = [*SMALL, "collector.backend=process", "collector.num_workers=2", "collector.total_frames=1024",
            "collector.init_random_frames=256",
            "updates.learning_starts=256", "eval.every_frames=0", "checkpoint.every_frames=512"]
    trainer = DQNTrainer(small_cfg(*args[len(SMALL):]), tmp_path / "run")
    summary = trainer.train()
    assert summary["frames"] == 1024 and summary["buffer_size"] == 1024
    assert summary["updates"] == (1024 - 256) // 4
    stored = trainer.buffer[torch.arange(1024)]
    # 2 workers x 16 fish: at least one trajectory id per env of both workers, none shared
    assert stored["collector", "traj_ids"].unique().numel() >= 32 and summary["episodes"] > 0
    resumed = DQNTrainer(small_cfg(*args[len(SMALL):], "collector.total_frames=1536"), tmp_path / "run", resume=True)
    assert resumed.counters["frames"] == 1024 and len(resumed.buffer) == 1024
    assert resumed.train()["frames"] == 1536
