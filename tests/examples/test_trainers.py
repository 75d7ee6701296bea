"""The example trainers (``examples/dqn``, ``examples/gats``) run Algorithm 1 phase by phase,
and give the same run as the ``gats-rl`` command for the same config: the same episodes,
evaluations, logged losses and final weights.

Each example's ``main(argv, run_dir)`` is imported and called with ``key=value`` overrides,
as on the command line; it returns its summary, its loop (the parts) and its phase timings.
"""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from gats_rl.checkpoint import load_checkpoint
from gats_rl.cli import main as cli
from gats_rl.planners import TreeSearchPolicy
from tests.helpers import SMALL_GDM

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
pytestmark = pytest.mark.usefixtures("one_thread")


def _load_main(name: str):
    """``examples/<name>/main.py`` as a module of its own name (every example has a ``main.py``:
    a cached ``main`` module of another example is set aside while it imports; ``sys.path`` is
    restored after)."""
    saved = sys.modules.pop("main", None)
    path = list(sys.path)
    try:
        spec = importlib.util.spec_from_file_location(f"example_{name}_main", EXAMPLES / name / "main.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # its `from <name>_utils import ...` reads examples/<name>/
    finally:
        if saved is not None:
            sys.modules["main"] = saved
        sys.path[:] = path
    return module


@pytest.fixture(scope="module")
def dqn():
    return _load_main("dqn")


@pytest.fixture(scope="module")
def gats():
    return _load_main("gats")


def _csv_rows(run: Path, name: str) -> list[tuple[int, float]]:
    text = (run / "logs" / "scalars" / f"{name}.csv").read_text().strip().splitlines()
    return [(int(step), float(value)) for step, value in (line.split(",") for line in text)]


def _moved(learner) -> bool:
    """Whether the online Q parameters left their initial values, which the target copy still holds
    (no target sync happens in these short runs)."""
    online = learner.loss.value_network_params.flatten_keys()
    target = learner.loss.target_value_network_params.flatten_keys()
    return any(not torch.equal(online[k], target[k]) for k in online.keys())


def _assert_same_run(a: Path, b: Path) -> int:
    """Both run folders hold the same episodes, evaluations and logged scalars (wall-clock
    ones aside), byte for byte, and checkpoints with equal tensors. Returns the files compared."""
    logs = sorted(p.relative_to(a) for p in (a / "logs").rglob("*.csv"))
    compared = [Path("episode_returns.csv"), Path("eval_returns.csv"),
                *(p for p in logs if p.name != "fps.csv" and "time" not in p.parts)]
    for rel in compared:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    sa, sb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    for key in ("loss", "optim", "greedy", "counters", "episode_log", "eval_log", "world_model", "q_prime",
                "optimism"):
        _assert_equal(sa.get(key), sb.get(key), key, skip=("wall_time",))
    return len(compared)


def _assert_equal(x, y, where, skip=()):
    if isinstance(x, dict):
        assert set(x) == set(y), where
        for k in x:
            if k not in skip:
                _assert_equal(x[k], y[k], f"{where}.{k}", skip)
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y), where
        for i, (u, v) in enumerate(zip(x, y)):
            _assert_equal(u, v, f"{where}[{i}]", skip)
    elif isinstance(x, torch.Tensor):
        assert torch.equal(x, y), where
    else:
        assert x == y, where


TINY_GOLDFISH = ["collector.total_frames=640", "collector.init_random_frames=128", "updates.learning_starts=128",
                 "updates.target_update_interval=100000", "eval.every_frames=320", "eval.episodes=2",
                 "eval.max_steps=50", "logger.progress=false"]


def test_dqn_example_gives_the_run_of_gats_rl_dqn(dqn, tmp_path):
    out = dqn.main(TINY_GOLDFISH, run_dir=tmp_path / "example")
    loop = out["loop"]
    assert out["summary"]["frames"] == 640 and len(loop.buffer) == 640  # 10 batches of 64, all stored
    assert out["summary"]["updates"] == (640 - 128) // 4  # one per updates.update_every=4 frames after learning_starts
    assert _moved(loop.learner) and loop.planner is None
    assert "action_value" not in loop.buffer[:4].keys()  # policy outputs are not stored
    run = out["run_dir"]
    assert [s for s, _ in _csv_rows(run, "eval/return")] == [320, 640]
    assert len(_csv_rows(run, "train/loss")) == (640 - 128) // 64
    assert set(out["timings"]) == {"1_collect", "2_store", "3_q_update", "4_eval"}
    for phase in out["timings"]:
        assert _csv_rows(run, f"time/{phase}")[0][1] > 0
    assert cli(["dqn", "--preset", str(EXAMPLES / "dqn" / "config.yaml"), "--run-dir", str(tmp_path / "cli"),
                *TINY_GOLDFISH]) == 0
    assert _assert_same_run(run, tmp_path / "cli") >= 5


def test_dqn_example_reads_the_atari_config_for_an_atari_game(dqn):
    utils = sys.modules["dqn_utils"]
    cfg = utils.load_example_config(["env.name=Pong", "collector.total_frames=16"])
    assert cfg["env"]["name"] == "Pong" and cfg["network"]["type"] == "nature_cnn"
    assert cfg["collector"]["total_frames"] == 16 and cfg["logger"]["exp_name"] == "dqn_pong"
    assert utils.load_example_config([])["env"]["name"] == "goldfish"


@pytest.mark.parametrize("extra", [[], ["dyna.enabled=true"]], ids=["exact", "exact+dyna"])
def test_gats_example_gives_the_run_of_gats_rl_gats(gats, tmp_path, monkeypatch, extra):
    roots = []  # batch sizes the planner was called on
    forward = TreeSearchPolicy.forward
    monkeypatch.setattr(TreeSearchPolicy, "forward", lambda self, td: roots.append(td.numel()) or forward(self, td))
    out = gats.main([*TINY_GOLDFISH, *extra], run_dir=tmp_path / "example")
    loop = out["loop"]
    # The collector acts through the planner once the random frames are done, (640 - 128) / 16 steps of
    # the 16 fish (+ one call when the collector reads the policy's outputs); evaluations plan for 2 envs.
    assert roots.count(16) >= (640 - 128) // 16 and roots.count(2) > 0
    assert out["summary"]["frames"] == 640 and len(loop.buffer) == 640
    assert out["summary"]["updates"] == (640 - 128) // 4
    assert loop.world_model is None and loop.q_prime is None and loop.c_learner is None
    assert _moved(loop.learner)
    assert [s for s, _ in _csv_rows(out["run_dir"], "eval/return")] == [320, 640]
    if extra:
        # the Dyna-Q stage after the planner stored tree transitions: the planner acted in the collector
        assert len(loop.generated) > 0
    else:
        assert loop.generated is None
    assert cli(["gats", "--preset", str(EXAMPLES / "gats" / "config.yaml"), "--run-dir", str(tmp_path / "cli"),
                *TINY_GOLDFISH, *extra]) == 0
    assert _assert_same_run(out["run_dir"], tmp_path / "cli") >= 5


def test_gats_example_on_pong_runs_every_phase_and_gives_the_run_of_gats_rl_gats(gats, tmp_path):
    args = ["planner.model=gdm", "collector.total_frames=256", "collector.init_random_frames=96",
            "updates.learning_starts=96", "planner.start_frames=96", "world_model.learning_starts=96",
            "buffer.size=1000", "buffer.storage=tensor", "eval.every_frames=0", "logger.progress=false",
            "checkpoint.every_frames=0", *SMALL_GDM]
    out = gats.main(args, run_dir=tmp_path / "example")
    loop, summary = out["loop"], out["summary"]
    steps = (256 - 96) // 16  # one GDM + RP step per world_model.update_every=16 frames
    assert summary["frames"] == 256 and len(loop.buffer) == 256
    assert loop.world_model.updates == summary["gdm_updates"] == steps
    assert summary["updates"] == (256 - 96) // 4
    assert _moved(loop.learner) and _moved(loop.c_learner)
    assert loop.q_prime is not None
    assert {"3_world_model", "4_q"} <= set(out["timings"])
    run = out["run_dir"]
    assert len(_csv_rows(run, "gdm/l2")) == len(_csv_rows(run, "q_prime/q_gap")) > 0
    assert cli(["gats", "--preset", str(EXAMPLES / "gats" / "config_gdm.yaml"), "--run-dir", str(tmp_path / "cli"),
                *args[1:]]) == 0
    assert _assert_same_run(run, tmp_path / "cli") >= 5
