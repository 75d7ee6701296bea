import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from gats_rl.checkpoint import atomic_save, check_config_compatible, load_checkpoint
from gats_rl.cli import main
from gats_rl.config import available_presets, load_config
from gats_rl.data.replay import make_replay_buffer
from gats_rl.trainers.dqn import RESUMABLE_CHANGES


def test_presets_resolve_base_and_overrides():
    full = load_config("dqn_pong")
    short = load_config("dqn_pong_cpu_short")
    assert full["collector"]["total_frames"] == 50_000_000  # full length kept in the preset
    assert short["collector"]["total_frames"] < full["collector"]["total_frames"]
    assert short["optim"] == full["optim"]  # inherited from base
    cfg = load_config("dqn_goldfish", ["optim.lr=1e-4", "env.goldfish.bucket=[4,0]", "+extra.flag=true"])
    assert cfg["optim"]["lr"] == pytest.approx(1e-4) and cfg["env"]["goldfish"]["bucket"] == [4, 0]
    assert cfg["extra"] == {"flag": True}
    assert {"dqn_goldfish", "dqn_pong", "dqn_pong_cpu_short"} <= set(available_presets())


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.lrr=1", r"unknown key 'optim.lrr'; keys here: \['lr', 'name'\]"),
        ("optimizer.lr=1", r"no section 'optimizer'"),
        ("optim.lr", r"must look like key.sub=value"),
    ],
)
def test_bad_override_names_the_key_and_what_exists(override, message):
    with pytest.raises(ValueError, match=message):
        load_config("dqn_goldfish", [override])


def test_unknown_preset_lists_presets():
    with pytest.raises(ValueError, match=r"unknown preset 'nope'.*dqn_goldfish"):
        load_config("nope")


def test_config_mismatch_names_differing_keys():
    a = load_config("dqn_goldfish")
    b = load_config("dqn_goldfish", ["loss.gamma=0.9", "collector.total_frames=5"])
    with pytest.raises(ValueError, match=r"loss.gamma: checkpoint has 0.99, config has 0.9"):
        check_config_compatible(a, b, mutable=RESUMABLE_CHANGES)
    check_config_compatible(a, load_config("dqn_goldfish", ["collector.total_frames=5"]), mutable=RESUMABLE_CHANGES)  # extending is fine


def test_settings_added_later_resume_old_checkpoints_at_their_old_meaning():
    """A checkpoint written before ``world_model.autocast`` existed resumes when the config
    keeps the old behaviour, and not when it asks for a new one."""
    from gats_rl.trainers.gdm import ADDED_SETTINGS
    from gats_rl.trainers.gdm import RESUMABLE_CHANGES as GDM_RESUMABLE

    current = load_config("gdm_pong")
    old = load_config("gdm_pong")
    del old["world_model"]["autocast"], old["world_model"]["model"]["generator_final_skip"]
    with pytest.raises(ValueError, match="world_model.autocast: checkpoint has '<missing>'"):
        check_config_compatible(old, current, mutable=GDM_RESUMABLE)
    check_config_compatible(old, current, mutable=GDM_RESUMABLE, added=ADDED_SETTINGS)
    with pytest.raises(ValueError, match="world_model.model.generator_final_skip: checkpoint has False, config has True"):
        check_config_compatible(old, load_config("gdm_pong", ["world_model.model.generator_final_skip=true"]),
                                mutable=GDM_RESUMABLE, added=ADDED_SETTINGS)
    # an added setting whose section the old config lacks is not invented
    check_config_compatible({"a": 1}, {"a": 1}, mutable=(), added={"world_model.autocast": None})


def test_atomic_save_leaves_old_file_on_failure(tmp_path):
    path = tmp_path / "ckpt.pt"
    atomic_save({"x": torch.ones(2)}, path)

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_save({"x": Unpicklable()}, path)
    assert torch.equal(load_checkpoint(path)["x"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp file left behind


def test_compact_frames_round_trip():
    rb = make_replay_buffer(64, 16, pixel_key="pixels")
    frames = torch.randint(0, 255, (40, 84, 84), dtype=torch.uint8)
    cur = torch.stack([frames[i : i + 4] for i in range(32)])
    nxt = torch.stack([frames[i + 1 : i + 5] for i in range(32)])
    td = TensorDict({"pixels": cur, "index_": torch.arange(32), ("next", "pixels"): nxt}, [32])
    rb.extend(td)
    stored = rb.storage[:]  # raw storage: one new frame per transition for "next"
    assert ("next", "pixels") not in stored.keys(True) and stored["next", "pixels_newest"].shape == (32, 1, 84, 84)
    batch = rb.sample()
    i = batch["index_"]
    assert torch.equal(batch["pixels"], cur[i]) and torch.equal(batch["next", "pixels"], nxt[i])


def test_cli_help_and_errors(capsys):
    out = subprocess.run([sys.executable, "-m", "gats_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "dqn" in out.stdout and "atari-info" in out.stdout
    assert main(["dqn", "--preset", "nope"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err
    assert main(["dqn", "optim.lrr=3"]) == 2
    assert "unknown key 'optim.lrr'" in capsys.readouterr().err
    assert main(["atari-info", "Pongg"]) == 2
    assert "unknown Atari game 'Pongg'" in capsys.readouterr().err.replace('"', "'")


def test_cli_print_config_and_atari_info(capsys):
    assert main(["dqn", "--print-config", "seed=7"]) == 0
    assert "seed: 7" in capsys.readouterr().out
    assert main(["atari-info", "Pong"]) == 0
    out = capsys.readouterr().out
    import ale_py
    from ale_py import roms

    ale = ale_py.ALEInterface()
    ale.loadROM(roms.get_rom_path("pong"))
    assert f"modes: {[int(m) for m in ale.getAvailableModes()]}" in out
    assert f"difficulties: {[int(d) for d in ale.getAvailableDifficulties()]}" in out


def test_cli_dqn_runs_and_writes_outputs(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["dqn", "--run-dir", str(run), "collector.total_frames=1024", "collector.init_random_frames=512",
            "updates.learning_starts=512", "eval.every_frames=512", "eval.episodes=2", "logger.progress=false"]
    assert main(args) == 0
    for name in ("returns.png", "summary.json", "episode_returns.csv", "eval_returns.csv", "config.yaml", "checkpoint.pt"):
        assert (run / name).stat().st_size > 0, name
    assert main(args) == 2  # refuses to overwrite
    assert "already holds a checkpoint" in capsys.readouterr().err
    assert main(["dqn", "--resume", str(run), "collector.total_frames=2048", "logger.progress=false"]) == 0
    assert '"frames": 2048' in capsys.readouterr().out
