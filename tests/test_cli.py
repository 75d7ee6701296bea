"""The gats-rl command."""

from __future__ import annotations

import subprocess
import sys

from gats_rl.cli import main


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
