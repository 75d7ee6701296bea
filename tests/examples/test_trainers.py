"""The example trainers (``examples/dqn``, ``examples/gats``) run end to end at tiny settings.

Each example's ``main(argv)`` is imported and called with ``key=value`` overrides, as
on the command line; it returns its counters and parts, and writes CSV scalars.
"""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from gats_rl.planners import TreeSearchPolicy
from tests.helpers import SMALL_GDM

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
pytestmark = pytest.mark.usefixtures("one_thread")


def _load_main(name: str):
    """``examples/<name>/main.py`` as a module of its own name. Every example has a ``main.py``
    and a ``utils.py``: the cached ``main``/``utils`` modules (another example's) are set aside
    while it imports, and ``sys.path`` is restored after."""
    saved = {k: sys.modules.pop(k) for k in ("main", "utils") if k in sys.modules}
    path = list(sys.path)
    try:
        spec = importlib.util.spec_from_file_location(f"example_{name}_main", EXAMPLES / name / "main.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # its `from utils import ...` reads examples/<name>/utils.py
    finally:
        sys.modules.pop("utils", None)
        sys.modules.update(saved)
        sys.path[:] = path
    return module


@pytest.fixture(scope="module")
def dqn():
    return _load_main("dqn")


@pytest.fixture(scope="module")
def gats():
    return _load_main("gats")


def _csv_rows(log_dir: Path, name: str) -> list[tuple[int, float]]:
    text = (log_dir / "scalars" / f"{name}.csv").read_text().strip().splitlines()
    return [(int(step), float(value)) for step, value in (line.split(",") for line in text)]


def _moved(learner) -> bool:
    """Whether the online Q parameters left their initial values, which the target copy still holds
    (no target sync happens in these short runs)."""
    online = learner.loss.value_network_params.flatten_keys()
    target = learner.loss.target_value_network_params.flatten_keys()
    return any(not torch.equal(online[k], target[k]) for k in online.keys())


TINY_GOLDFISH = ["collector.total_frames=640", "collector.init_random_frames=128", "updates.learning_starts=128",
                 "updates.target_update_interval=100000", "eval.every_frames=320", "eval.episodes=2",
                 "eval.max_steps=50", "logger.progress=false"]


def test_dqn_example_on_goldfish(dqn, tmp_path):
    out = dqn.main([*TINY_GOLDFISH, f"logger.log_dir={tmp_path}"])
    assert out["frames"] == 640 and len(out["buffer"]) == 640  # 10 batches of 64, all stored
    assert out["updates"] == (640 - 128) // 4  # one per updates.update_every=4 frames after learning_starts
    assert _moved(out["learner"])
    assert "action_value" not in out["buffer"][:4].keys()  # policy outputs are not stored
    log = out["log_dir"]
    assert log.parent == tmp_path
    assert [s for s, _ in _csv_rows(log, "eval/return")] == [320, 640]
    assert len(_csv_rows(log, "train/loss")) == (640 - 128) // 64
    assert set(out["timings"]) == {"1_collect", "2_store", "3_q_update", "4_eval"}
    for phase in out["timings"]:
        assert _csv_rows(log, f"time/{phase}")[0][1] > 0


def test_dqn_example_reads_the_atari_config_for_an_atari_game(dqn):
    cfg = dqn.load_example_config(["env.name=Pong", "collector.total_frames=16"])
    assert cfg["env"]["name"] == "Pong" and cfg["network"]["type"] == "nature_cnn"
    assert cfg["collector"]["total_frames"] == 16 and cfg["logger"]["exp_name"] == "dqn_pong"
    assert dqn.load_example_config([])["env"]["name"] == "goldfish"


@pytest.mark.parametrize("extra", [[], ["dyna.enabled=true"]], ids=["exact", "exact+dyna"])
def test_gats_example_on_goldfish_with_the_exact_model(gats, tmp_path, monkeypatch, extra):
    roots = []  # batch sizes the planner was called on
    forward = TreeSearchPolicy.forward
    monkeypatch.setattr(TreeSearchPolicy, "forward", lambda self, td: roots.append(td.numel()) or forward(self, td))
    out = gats.main([*TINY_GOLDFISH, f"logger.log_dir={tmp_path}", *extra])
    # The collector acts through the planner once the random frames are done, (640 - 128) / 16 steps of
    # the 16 fish (+ one call when the collector reads the policy's outputs); evaluations plan for 2 envs.
    assert roots.count(16) >= (640 - 128) // 16 and roots.count(2) > 0
    assert out["frames"] == 640 and len(out["buffer"]) == 640
    assert out["updates"] == {"world_model": 0, "q": (640 - 128) // 4, "q_prime": 0, "bonus": 0}
    assert out["world_model"] is None and out["q_prime"] is None and out["c_learner"] is None
    assert _moved(out["learner"])
    # the exact model needs no world model, Q' or bonus network: those phases never ran
    assert set(out["timings"]) == {"1_collect", "1_store", "3_q", "6_eval"}
    assert [s for s, _ in _csv_rows(out["log_dir"], "eval/return")] == [320, 640]
    if extra:
        # the Dyna-Q stage after the planner stored tree transitions: the planner acted in the collector
        assert len(out["generated"]) > 0
    else:
        assert out["generated"] is None


def test_gats_example_on_pong_with_the_learned_world_model(gats, tmp_path):
    out = gats.main(["planner.model=gdm", "collector.total_frames=256", "collector.init_random_frames=96",
                     "updates.learning_starts=96", "planner.start_frames=96", "world_model.learning_starts=96",
                     "buffer.size=1000", "buffer.storage=tensor", "eval.every_frames=0", "logger.progress=false",
                     f"logger.log_dir={tmp_path}", *SMALL_GDM])
    steps = (256 - 96) // 16  # one GDM + RP step per world_model.update_every=16 frames
    assert out["frames"] == 256 and len(out["buffer"]) == 256
    assert out["world_model"].updates == steps
    assert out["updates"] == {"world_model": steps, "q": (256 - 96) // 4, "q_prime": steps, "bonus": (256 - 96) // 4}
    assert _moved(out["learner"]) and _moved(out["c_learner"])
    assert out["q_prime"] is not None
    assert set(out["timings"]) == {"1_collect", "1_store", "2_world_model", "3_q", "4_q_prime", "5_bonus"}
    log = out["log_dir"]
    assert len(_csv_rows(log, "gdm/l2")) > 0 and len(_csv_rows(log, "q_prime/q_gap")) > 0
    assert len(_csv_rows(log, "optimism/loss")) > 0
