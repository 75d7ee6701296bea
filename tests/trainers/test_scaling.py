"""Collection on several workers: TorchRL's multi-process collector and Ray actors, for
DQN and GATS-2 on Goldfish. Every frame is counted once and stored once, both workers
contribute, trajectory ids never collide (across workers and across a resume), and the
workers act with the learner's weights as of the last sync (a checksum every transition
carries)."""

from __future__ import annotations

import importlib.util
import os

import pytest
import torch

from gats_rl.config import load_config
from gats_rl.trainers.loop import DQNTrainer, GATSTrainer, TrainingInterrupted
from tests.helpers import SMALL_GOLDFISH

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install -e '.[ray]')")

RUN = [*SMALL_GOLDFISH, "env.num_envs=4", "collector.frames_per_batch=64", "collector.total_frames=768",
       "collector.init_random_frames=128", "updates.learning_starts=128", "exploration.annealing_frames=2000",
       "updates.target_update_interval=100", "eval.every_frames=0", "logger.progress=false",
       "checkpoint.every_frames=0", "collector.num_workers=2", "collector.log_checksum=true",
       "collector.ray.num_cpus=2"]


def recording(trainer_cls):
    """A constructor of ``trainer_cls`` whose trainer keeps, per batch (``on_batch``), the
    checksums the workers wrote and the learner's at that time, and calls its ``spies``."""

    def record(trainer, data):
        trainer.planned.append("plan_value" in data.keys())
        trainer.seen.append((trainer.counters["batches"], data["policy_checksum"].reshape(-1).unique().tolist(),
                             trainer.checksum.checksum()))
        for spy in trainer.spies:
            spy(data)

    def make(*args, **kwargs):
        trainer = trainer_cls(*args, on_batch=record, **kwargs)
        trainer.seen, trainer.planned, trainer.spies = [], [], []
        return trainer

    return make


def check_run(trainer, summary, total, sync_every):
    assert summary["frames"] == total and len(trainer.buffer) == total  # counted once, stored once
    stored = trainer.buffer[torch.arange(total)]
    worker = stored["collector", "worker"]
    assert worker.unique().tolist() == [0, 1] and int((worker == 0).sum()) == total // 2
    ids = stored["collector", "traj_ids"]
    for t in ids.unique():  # a trajectory id belongs to one worker only
        assert worker[ids == t].unique().numel() == 1
    assert ids.unique().numel() >= 2 * 4  # at least one trajectory per env of each worker
    # The workers act with the weights of the last sync (checksum of what was sent).
    assert summary["updates"] > 0 and len(trainer.sync_log) == summary["batches"] // sync_every
    # before the first logged sync, the workers hold the initial weights (the learner's
    # checksum at the first batch: updates come after it)
    sent = {0: trainer.seen[0][2], **dict(trainer.sync_log)}
    changed = 0
    random_batches = 128 // 64  # collector.init_random_frames: a random policy writes no checksum
    assert all(sums == [0.0] for _, sums, _ in trainer.seen[:random_batches])
    for batch, worker_sums, _ in trainer.seen[random_batches:]:
        last_sync = max(b for b in sent if b < batch)
        assert worker_sums == pytest.approx([sent[last_sync]] * len(worker_sums), rel=0, abs=1e-9), batch
        changed += sent[last_sync] != trainer.seen[0][2]
    assert changed > 0  # the weights did change between syncs, and the workers followed


def test_dqn_on_two_workers_counts_stores_labels_and_syncs_exactly(tmp_path):
    """(DQN on Ray is checked by the kill-and-resume test; GATS-2 on Ray by the full check.)"""
    cfg = load_config("dqn_goldfish", [*RUN, "collector.backend=process"])
    trainer = recording(DQNTrainer)(cfg, tmp_path / "run")
    check_run(trainer, trainer.train(), 768, 1)


@pytest.mark.parametrize("backend, sync_every", [("process", 1), pytest.param("ray", 2, marks=needs_ray)])
def test_gats2_planner_on_two_workers_plans_with_the_synced_weights(tmp_path, backend, sync_every):
    cfg = load_config("gats_goldfish", [*RUN, f"collector.backend={backend}", f"collector.sync_every={sync_every}"])
    trainer = recording(GATSTrainer)(cfg, tmp_path / "run")
    summary = trainer.train()
    assert summary["planner_depth"] == 2
    check_run(trainer, summary, 768, sync_every)
    assert all(trainer.planned)  # every batch came from the workers' planners (their Xi is in it)


# (Ray's: ~50 s, `slow`; the default run keeps the process backend's, and a Ray test below)
@pytest.mark.parametrize("backend, trainer_cls", [("process", DQNTrainer), ("process", GATSTrainer),
                                                  pytest.param("ray", DQNTrainer, marks=[needs_ray, pytest.mark.slow])])
def test_a_killed_multi_worker_run_resumes_its_counters_and_new_trajectory_ids(tmp_path, backend, trainer_cls):
    args = [*RUN, f"collector.backend={backend}", "checkpoint.every_frames=256", "checkpoint.save_buffer=true"]
    preset = "gats_goldfish" if trainer_cls is GATSTrainer else "dqn_goldfish"

    def crash(counters):
        if counters["frames"] >= 448:
            raise TrainingInterrupted("simulated kill")

    with pytest.raises(TrainingInterrupted):
        trainer_cls(load_config(preset, args), tmp_path / "run", stop_hook=crash).train()
    resumed = trainer_cls(load_config(preset, args), tmp_path / "run", resume=True)
    saved_q = {k: v.clone() for k, v in resumed.q.state_dict().items()}
    assert resumed.counters["frames"] == 256 and len(resumed.buffer) == 256
    before = resumed.buffer[torch.arange(256)]["collector", "traj_ids"]
    assert resumed.counters["traj_id_offset"] == int(before.max()) + 1
    summary = resumed.train()
    assert summary["frames"] == 768 and len(resumed.buffer) == 768
    # the resumed run learned on from the checkpoint's weights, and its workers acted with them
    assert any(not torch.equal(v, resumed.q.state_dict()[k]) for k, v in saved_q.items())
    assert summary["updates"] == (768 - 128) // 4
    stored = resumed.buffer[torch.arange(768)]
    after = stored["collector", "traj_ids"][256:]
    assert int(after.min()) > int(before.max())  # ids after the resume do not reuse earlier ones
    worker = stored["collector", "worker"]
    assert int((worker == 0).sum()) == int((worker == 1).sum()) == 384  # both workers, half each
    for t in stored["collector", "traj_ids"].unique():
        assert worker[stored["collector", "traj_ids"] == t].unique().numel() == 1


def test_the_ray_weight_sync_waits_as_long_as_collector_ray_connect_timeout_s(monkeypatch):
    """TorchRL 0.14 waits a module constant (60 s) for the actors to join its Ray weight sync;
    the builder sets it from the config, and the constant still exists in this TorchRL."""
    import datetime

    from torchrl.weight_update import _ray

    from gats_rl.trainers.collectors import set_ray_weight_sync_timeout

    # TorchRL's constant (60 s, unless a Ray test in this process already raised it)
    assert isinstance(_ray._DIST_TIMEOUT, datetime.timedelta)
    monkeypatch.setattr(_ray, "_DIST_TIMEOUT", datetime.timedelta(seconds=60))  # restored after the test
    set_ray_weight_sync_timeout(float(load_config("dqn_goldfish")["collector"]["ray"]["connect_timeout_s"]))
    assert _ray._DIST_TIMEOUT == datetime.timedelta(seconds=300)


def test_bad_collector_settings_say_what_is_allowed(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="collector.backend 'direct' runs one worker .* got collector.num_workers=2"):
        DQNTrainer(load_config("dqn_goldfish", [*RUN, "collector.backend=direct"]), tmp_path / "a")
    with pytest.raises(ValueError, match=r"frames_per_batch \(63\) must be a multiple of collector.num_workers \(2\)"):
        DQNTrainer(load_config("dqn_goldfish", [*RUN, "collector.backend=process", "collector.frames_per_batch=63"]),
                   tmp_path / "b")
    with pytest.raises(ValueError, match="dyna.enabled with collector.backend 'process' is not supported yet"):
        GATSTrainer(load_config("gats_goldfish", [*RUN, "collector.backend=process", "dyna.enabled=true"]),
                    tmp_path / "c")
    with pytest.raises(ValueError, match="collector.pin_workers pins each collector worker .* backend 'direct' has no"):
        DQNTrainer(load_config("dqn_goldfish", [*RUN, "collector.backend=direct", "collector.num_workers=1",
                                                "collector.pin_workers=true"]), tmp_path / "e")
    from gats_rl.trainers.collectors import collector_backend

    pong = ["collector.backend=process", "collector.num_workers=2", "env.atari.pin_threads=true"]
    with pytest.raises(ValueError, match="env.atari.pin_threads with collector.backend 'process' would pin every"):
        collector_backend(load_config("dqn_pong", pong))
    assert collector_backend(load_config("dqn_pong", [*pong, "collector.pin_workers=true"])) == ("process", 2)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ValueError, match=r"needs Ray, which is not installed: pip install -e '\.\[ray\]'"):
        DQNTrainer(load_config("dqn_goldfish", [*RUN, "collector.backend=ray"]), tmp_path / "d")


def test_gats_with_wasserstein_optimism_on_two_process_workers(tmp_path):
    """Optimism on workers (GATS on Pong's learned model): every worker acts by
    argmax Xi + C with the bonus network C, the generator and Q of the last sync, while
    C, Q and the GDM learn in the main process."""
    from tests.trainers.test_gats import _tiny_pong

    args = _tiny_pong("collector.total_frames=192", "optimism.enabled=true", "collector.backend=process",
                      "collector.num_workers=2", "collector.log_checksum=true", "collector.frames_per_batch=16")
    trainer = recording(GATSTrainer)(load_config("gats_pong_cpu_short", args), tmp_path / "run")
    before = [p.detach().clone() for p in trainer.c_net.parameters()]
    seen_optimistic = []

    def spy(data):
        seen_optimistic.append(bool(data["policy_checksum"].ne(0).all()))
        if seen_optimistic[-1]:  # the workers acted by argmax of the Xi + C they wrote, C non-zero
            action = data["action"].argmax(-1) if data["action"].shape[-1] == 6 else data["action"]
            assert torch.equal(action.reshape(-1), data["optimistic_value"].argmax(-1).reshape(-1))
            assert not torch.equal(data["optimistic_value"], data["plan_value"])

    trainer.spies.append(spy)
    summary = trainer.train()
    assert summary["frames"] == 192 and len(trainer.buffer) == 192
    worker = trainer.buffer[torch.arange(192)]["collector", "worker"]
    assert worker.unique().tolist() == [0, 1]
    planned = seen_optimistic[96 // 16:]
    assert planned and all(planned)  # after the warm-up, every batch came from optimistic planners
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.c_net.parameters()))  # C learned
    sent = {0: trainer.seen[0][2], **dict(trainer.sync_log)}
    changed = 0
    for batch, worker_sums, _ in trainer.seen[96 // 16:]:
        last_sync = max(b for b in sent if b < batch)
        assert worker_sums == pytest.approx([sent[last_sync]] * len(worker_sums), rel=0, abs=1e-9), batch
        changed += sent[last_sync] != trainer.seen[0][2]
    assert changed > 0


@pytest.mark.parametrize("atari_threads, expected", [(None, 1), (2, 2)])
def test_a_workers_atari_env_runs_as_many_emulator_threads_as_the_worker_threads(monkeypatch, atari_threads,
                                                                                  expected):
    """A worker's ``vector`` Atari env follows ``collector.worker_threads``, unless
    ``env.atari.num_threads`` says otherwise: 2 workers on 2 cores would otherwise start an
    emulator thread per core each, 4 threads on 2 cores."""
    import os

    from gats_rl.trainers.collectors import EnvFactory

    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # (it runs in this process here)
    overrides = ["env.num_envs=4", "collector.worker_threads=1"]
    if atari_threads is not None:
        overrides.append(f"env.atari.num_threads={atari_threads}")
    cfg = load_config("dqn_pong", overrides)
    env = EnvFactory(cfg, seed=0, threads=cfg["collector"]["worker_threads"])()
    assert env.backend_name == "vector" and env.num_threads == min(expected, os.cpu_count())
    env.close()
    assert cfg["env"]["atari"]["num_threads"] == atari_threads  # the learner's config is left as it was


def test_a_workers_ale_backend_env_gets_no_emulator_threads(monkeypatch):
    from gats_rl.trainers.collectors import EnvFactory

    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)
    cfg = load_config("dqn_pong", ["env.num_envs=2", "+env.atari.backend=ale"])
    env = EnvFactory(cfg, seed=0, threads=1)()  # (the 'ale' backend refuses num_threads)
    assert env.backend_name == "ale" and env.num_threads is None
    env.close()


def test_worker_cores_give_each_worker_its_own_cores_round_robin():
    from gats_rl.trainers.collectors import worker_cores

    assert [worker_cores(i, 1, [0, 1]) for i in range(3)] == [{0}, {1}, {0}]
    assert [worker_cores(i, 2, range(4)) for i in range(3)] == [{0, 1}, {2, 3}, {0, 1}]
    assert worker_cores(1, 1, [5, 3]) == {5}  # the cores this process may use, in order
    assert worker_cores(0, 3, [0, 1]) == {0, 1}  # more threads than cores: all of them


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and 2 usable cores")
@pytest.mark.parametrize("backend, pin", [("process", True), ("process", False),  # (Ray's: `slow`, ~25 s)
                                          pytest.param("ray", True, marks=[needs_ray, pytest.mark.slow])])
def test_pinned_workers_each_act_on_their_own_core(backend, pin):
    """``collector.pin_workers``: each worker (process or Ray actor) pins itself before it
    builds its env, so the thread that steps the env and runs the policy is on its core alone."""
    from tensordict.nn import TensorDictSequential

    from gats_rl.envs.factory import make_env
    from gats_rl.trainers.collectors import make_collector
    from gats_rl.value import make_q_network
    from tests.helpers import CoresProbe

    cfg = load_config("dqn_goldfish", [*RUN, f"collector.backend={backend}", "collector.init_random_frames=0",
                                       "collector.total_frames=64", f"collector.pin_workers={str(pin).lower()}"])
    policy = TensorDictSequential(make_q_network(cfg, make_env(cfg, seed=0)), CoresProbe())
    collector = make_collector(cfg, None, policy)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    seen = [data[w]["worker_cores"].unique().tolist() for w in range(2)]
    cores = sorted(os.sched_getaffinity(0))
    if pin:
        assert seen == [[1 << cores[0]], [1 << cores[1]]]
    else:
        assert seen == [[sum(1 << c for c in cores)]] * 2
