"""Shared fixtures: one intra-op thread for the training tests, and the collected Pong frames,
the trained tiny GDM run and the tiny DQN run that several test files read."""

from __future__ import annotations

import contextlib
import os
import random

import numpy as np
import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Test workers side by side (pytest-xdist, `-n`): one intra-op thread each, and for the
    # processes they start, since two 2-thread processes on 2 cores slow each other down
    # many times over.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

from gats_rl.cli import main
from gats_rl.config import load_config
from gats_rl.data.frames import collect_frames
from gats_rl.data.replay import make_replay_buffer
from gats_rl.trainers.gdm import GDMTrainer
from tests.helpers import TEST_FRAMES, TRAIN_FRAMES, collect, gdm_train_cfg


def pytest_configure(config):
    # The Goldfish study's compiled loop into numba's on-disk cache once, before any test worker
    # starts (pytest-xdist's controller): on a fresh clone every process that ran it first
    # compiled it, ~12 s each, the two test workers and the studies' spawned workers alike.
    if not hasattr(config, "workerinput"):
        from gats_rl.study.compiled import warm_cache

        with _threads(1):
            warm_cache()


@contextlib.contextmanager
def _threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@pytest.fixture(autouse=True)
def _fixed_global_seeds():
    """Each test starts from the same global RNG state, whichever tests ran before it on its
    worker: under pytest-xdist that order varies from run to run, and a test that drew from
    torch's global stream (an action spec's rand()) failed in CI on one such order."""
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)


@pytest.fixture
def one_thread():
    """One intra-op thread: on the shared 2-core machine two threads fighting another
    process's work ran the world-model trainings ~10x slower than one."""
    with _threads(1):
        yield


# ------------------------------------------------------------------------ learning
@pytest.fixture(scope="session")
def game_buffers():
    with _threads(1):
        train = make_replay_buffer(3000, 8, pixel_key="pixels")
        train.extend(collect(2400, seed=0))
        test = make_replay_buffer(1000, 8, pixel_key="pixels")
        test.extend(collect(500, seed=5, policy_seed=7))
        return train, test
@pytest.fixture(scope="session")
def data(tmp_path_factory):
    with _threads(1):
        root = tmp_path_factory.mktemp("gdm_data")
        # Episodes cut at 100 agent steps (400 emulator frames), so a few hundred frames
        # hold several episode ends; a random Pong game lasts ~800 steps.
        meta = collect_frames("Pong", TRAIN_FRAMES, root / "train", seed=1, atari={"max_episode_frames": 400},
                              frames_per_batch=128, progress=False)
        assert main(["collect", "--game", "Pong", "--frames", str(TEST_FRAMES), "--out", str(root / "test"),
                     "--seed", "2"]) == 0
        return {"train": root / "train", "test": root / "test", "meta": meta}
@pytest.fixture(scope="session")
def trained(data, tmp_path_factory):
    with _threads(1):
        run = tmp_path_factory.mktemp("gdm_run") / "run"
        trainer = GDMTrainer(gdm_train_cfg("train.iterations=4"), run, data["train"], data["test"])
        summary = trainer.train()
        return run, trainer, summary
# ----------------------------------------------------------------------- eval, rollouts
@pytest.fixture(scope="session")
def dqn_run(tmp_path_factory):
    """A real (barely trained) DQNTrainer run on Pong, for --dqn and --policy."""
    with _threads(1):
        from gats_rl.trainers.loop import DQNTrainer

        run = tmp_path_factory.mktemp("dqn") / "run"
        cfg = load_config("dqn_pong", [
            "collector.total_frames=64", "collector.init_random_frames=32", "updates.learning_starts=32",
            "buffer.size=256", "buffer.storage=tensor", "eval.every_frames=0", "checkpoint.every_frames=0",
            "checkpoint.save_buffer=false", "logger.progress=false"])
        trainer = DQNTrainer(cfg, run)
        trainer.train()
        return run, trainer
