"""Bad input is a clear error: the key, the value and what is allowed, with exit status 2
(the list of the reliability issue), checked once against the schema."""

from __future__ import annotations

import pytest
import torch

from gats_rl.cli import main
from gats_rl.config import available_presets, load_config
from gats_rl.schema import SCHEMA, ConfigError, validate_config


@pytest.mark.parametrize("preset", available_presets())
def test_every_shipped_preset_passes_the_schema(preset):
    validate_config(load_config(preset))


@pytest.mark.parametrize("args, message", [
    (["dqn", "optim.lr=abc"], "optim.lr = 'abc' is not allowed: it must be a number > 0"),
    (["dqn", "collector.total_frames=abc"], "collector.total_frames = 'abc' is not allowed: it must be an integer >= 1"),
    (["dqn", "optim=3"], "optim must be a mapping (a section of settings), got 3"),
    (["dqn", "collector.frames_per_batch=0"], "collector.frames_per_batch = 0 is not allowed: it must be an integer >= 1"),
    (["dqn", "env.num_envs=0"], "env.num_envs = 0 is not allowed: it must be an integer >= 1"),
    (["dqn", "collector.total_frames=0"], "collector.total_frames = 0 is not allowed"),
    (["dqn", "collector.total_frames=-100"], "collector.total_frames = -100 is not allowed"),
    (["dqn", "collector.total_frames=2.5"], "collector.total_frames = 2.5 is not allowed: it must be an integer"),
    (["dqn", "loss.gamma=1.5"], "loss.gamma = 1.5 is not allowed: it must be a number >= 0 and <= 1"),
    (["dqn", "buffer.storage=disk"], "buffer.storage = 'disk' is not allowed: it must be one of 'tensor', 'memmap'"),
    (["dqn", "optim.lr=[1,"], "override 'optim.lr=[1,': the value '[1,' is not valid YAML"),
    (["gats", "planner.depth=-1"], "planner.depth = -1 is not allowed: it must be an integer >= 0"),
    (["dqn", "--preset", "dqn_pong", "env.atari.num_threads=0"],
     "env.atari.num_threads = 0 is not allowed: it must be an integer >= 1"),
    (["gats", "--env", "pong", "world_model.autocast=fp8"], "world_model.autocast = 'fp8' is not allowed: it must be one of null, 'bfloat16'"),
    (["goldfish", "--seeds", "0"], "study.seeds = 0 is not allowed: it must be an integer >= 1"),
    (["goldfish", "--steps", "0"], "study.steps = 0 is not allowed: it must be an integer >= 1"),
])
def test_bad_values_exit_2_naming_key_value_and_what_is_allowed(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


def test_a_preset_that_is_not_yaml(tmp_path, capsys):
    bad = tmp_path / "mine.yaml"
    bad.write_text("seed: [1,\n")
    assert main(["dqn", "--preset", str(bad)]) == 2
    assert f"preset {bad} is not valid YAML" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["empty", "truncated", "random"])
def test_resuming_from_a_damaged_checkpoint_exits_2(tmp_path, capsys, damage):
    run = tmp_path / "run"
    args = ["dqn", "--run-dir", str(run), "collector.total_frames=256", "collector.init_random_frames=128",
            "updates.learning_starts=128", "eval.every_frames=0", "logger.progress=false"]
    assert main(args) == 0
    ckpt = run / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes({"empty": b"", "truncated": data[: len(data) // 3],
                      "random": torch.randint(0, 256, (4096,), dtype=torch.uint8).numpy().tobytes()}[damage])
    capsys.readouterr()
    assert main(["dqn", "--resume", str(run), "collector.total_frames=512", "logger.progress=false"]) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {ckpt} is damaged or not a gats_rl checkpoint" in err and "Traceback" not in err


def test_trainers_validate_a_config_given_as_a_dict(tmp_path):
    from gats_rl.trainers.loop import DQNTrainer

    cfg = load_config("dqn_goldfish")
    cfg["buffer"]["batch_size"] = 0
    with pytest.raises(ConfigError, match="buffer.batch_size = 0 is not allowed"):
        DQNTrainer(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing written before the check


def test_every_schema_key_is_read_by_some_preset_or_named_in_the_code():
    """The schema does not drift: each key exists in a shipped preset (or is an
    optional one the code reads with a default)."""
    optional = {"env.goldfish.start", "env.goldfish.bucket", "buffer.scratch_dir", "optim.alpha", "optim.eps",
                "optim.centered", "optim.weight_decay", "optim.momentum", "exploration.eps", "network.in_key",
                "network.activation", "env.action_encoding", "updates.target_update_steps", "planner.model_dtype",
                "planner.start_frames", "world_model.update_every", "world_model.learning_starts",
                "checkpoint.every_iterations", "checkpoint.every_frames", "sampler.power"}
    seen = set()
    for preset in available_presets():
        cfg = load_config(preset)
        stack = [("", cfg)]
        while stack:
            prefix, node = stack.pop()
            for k, v in node.items():
                key = f"{prefix}{k}"
                seen.add(key)
                if isinstance(v, dict):
                    stack.append((key + ".", v))
    missing = [k for k in SCHEMA if k not in seen and k not in optional and not k.endswith("sampler.power")]
    assert not missing, missing


def test_schema_defaults_fill_the_sections_a_config_has_and_no_others():
    """One home per setting: a config that lacks a key gets the schema's default, in the
    sections it has (sections below them, such as ``planner.uct``, are created), never in
    a section it lacks; a value it gives is kept."""
    import copy

    cfg = load_config("gats_goldfish", ["planner.max_tree_bytes=1000"])
    del cfg["planner"]["uct"], cfg["dyna"]["num"], cfg["collector"]["ray"]
    out = validate_config(copy.deepcopy(cfg))
    assert out["planner"]["uct"] == {"num_simulations": 20, "max_depth": 10, "exploration": "puct", "c": None,
                                     "prior_temperature": 1.0, "backup": "max", "action_rule": "max_value"}
    assert out["dyna"]["num"] == 4 and out["collector"]["ray"]["connect_timeout_s"] == 300
    assert out["planner"]["max_tree_bytes"] == 1000  # given: kept
    assert "world_model" not in out and "atari" not in out["env"] and "q_prime" not in load_config("dqn_goldfish")
    assert "planner" not in load_config("dqn_goldfish")  # DQN: no planner section is invented


def test_every_schema_default_is_a_value_its_key_allows():
    from gats_rl.schema import Flag, Setting, absent_values, defaults

    bad = {k: v.default for k, v in SCHEMA.items() if isinstance(v, Setting) and not v.ok(v.default)}
    assert not bad, bad
    assert len(defaults()) > 50 and defaults().keys() == absent_values().keys()
    assert Setting(Flag(), True, absent=False).absent_value is False and Setting(Flag(), True).absent_value is True
